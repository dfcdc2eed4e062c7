"""The latent-fidelity probe on a trained tiny run, and its metrics on known inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from eva_lab.data.episodes import Episode, load_episodes
from eva_lab.futures import mean_future
from probes.common import evaluation_episodes, open_run
from probes.fidelity import run_probe
from probes.fidelity_metrics import frechet_distance, inception_status, kernel_distance
from probes.fidelity_plan import CONDITIONS, FidelityResult, horizons, pair_frames, selected_rows

PROBED_FRAMES = 12


@pytest.fixture(scope="module")
def probed(tiny_run, tmp_path_factory):
    """One fidelity probe on a private copy of the tiny run: (run path, result, the JSON as written)."""
    from tests.fixtures_tiny_run import private_copy

    run = private_copy(tiny_run, tmp_path_factory.mktemp("fidelity") / "run")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        result, path = run_probe(run, max_frames=PROBED_FRAMES, examples=1, n_boot=200)
    finally:
        torch.set_num_threads(threads)
    return run, result, json.loads(path.read_text())


def _measured_frames(run) -> tuple[list[Episode], list[tuple[int, int]], int]:
    """The evaluation episodes, the (episode, t) pairs the probe measured (``PROBED_FRAMES`` of them) and H."""
    run_dir, config = open_run(run)
    episodes, _ = evaluation_episodes(run_dir, config)
    horizon = config.action.horizon
    pairs = pair_frames(episodes, horizon)
    return episodes, [pairs[r] for r in selected_rows(len(pairs), PROBED_FRAMES)], horizon


def _episode(key: str, frames: torch.Tensor) -> Episode:
    length = frames.shape[0]
    return Episode(
        key, "task", "do it", frames, torch.zeros(length, 4), torch.zeros(1, 3), torch.ones(1, dtype=torch.bool)
    )


def test_frechet_distance_is_zero_for_one_set_and_the_squared_shift_for_a_moved_one():
    x = torch.randn(400, 5, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    assert frechet_distance(x, x) == pytest.approx(0.0, abs=1e-6)
    assert frechet_distance(x, x + 2.0) == pytest.approx(5 * 4.0, rel=1e-6)


def test_kid_subsets_never_exceed_the_sample_and_separate_shifted_sets():
    g = torch.Generator().manual_seed(1)
    x, same = torch.randn(12, 4, generator=g), torch.randn(12, 4, generator=g)
    shifted, _, subset = kernel_distance(x, same + 3.0, seed=0)
    assert subset == 12
    assert shifted > 10 * abs(kernel_distance(x, same, seed=0)[0])


def test_selected_rows_are_evenly_spaced_and_capped():
    assert selected_rows(5, None).tolist() == [0, 1, 2, 3, 4]
    assert selected_rows(9, 3).tolist() == [0, 4, 8]
    with pytest.raises(ValueError, match="max_frames must be None .* got 0"):
        selected_rows(9, 0)


@pytest.mark.parametrize(
    ("arguments", "field"),
    [
        ({"examples": 0}, "examples"),
        ({"examples": 10_000}, "examples"),  # more rows than pairs measured
        ({"checkpoint": "../stage3"}, "checkpoint"),
        ({"max_frames": -3}, "max_frames"),
        ({"seed": -1}, "seed"),
        ({"batch_size": 0}, "batch_size"),
        ({"n_boot": 2.5}, "n_boot"),
        ({"checkpoint": ""}, "checkpoint"),
    ],
)
def test_fidelity_probe_names_the_bad_argument_and_its_value(tiny_run, arguments, field):
    value = next(iter(arguments.values()))
    with pytest.raises(ValueError, match=rf"^{field} must be .*, got {value!r}$"):
        run_probe(tiny_run, **arguments)


def test_fidelity_command_prints_the_table_of_the_library_result(tiny_run, tmp_path, capsys):
    from eva_lab.cli import main
    from tests.fixtures_tiny_run import private_copy

    run = private_copy(tiny_run, tmp_path / "run")
    assert main(["probe", "fidelity", "--run", str(run), "--max-frames", "4", "--examples", "1"]) == 0
    printed = capsys.readouterr().out
    assert "latent future fidelity vs raw o_t+8 (4 frames)" in printed
    assert "Stage 2 -> Stage 3 SSIM change" in printed and "probe fidelity: wrote" in printed
    assert json.loads((run / "probes" / "fidelity.json").read_text())["frames"]["frames"] == 4


def test_fidelity_probe_decodes_six_conditions_against_the_future_frame(probed, capsys):
    run, result, data = probed
    assert capsys.readouterr().out == ""  # the library prints nothing; the command prints the table
    assert isinstance(result, FidelityResult)
    assert [c["ssim"] for c in data["conditions"]] == [c.ssim for c in result.conditions]
    assert [c["condition"] for c in data["conditions"]] == list(CONDITIONS)
    assert data["horizon"] == 8 and data["frames"]["frames"] == PROBED_FRAMES
    for c in data["conditions"]:
        assert c["frames"] == PROBED_FRAMES and c["images"] == 2 * PROBED_FRAMES  # two views per frame
        assert -1 <= c["ssim"] <= 1 and c["fd"] >= 0 and np.isfinite(c["kid"])
        assert (c["latent_l1"] is None) == (c["condition"] == "ceiling")
    by = {c["condition"]: c for c in data["conditions"]}
    assert by["ceiling"]["latent_cosine"] is None and 0 < by["gt_action"]["latent_l1"]
    assert data["metrics"]["fd_label"] == "FD (efficientnet-lite0 pooled)"
    available, _ = inception_status()
    assert all((c["inception_fid"] is not None) == available for c in data["conditions"])
    for change in data["stage2_to_stage3"].values():
        assert change["n"] == PROBED_FRAMES and change["low"] <= change["mean"] <= change["high"]
    for reference, changes in data["gt_action_vs_references"].items():
        assert changes["latent_l1"]["mean"] == pytest.approx(by["gt_action"]["latent_l1"] - by[reference]["latent_l1"])
        assert changes["ssim"]["mean"] == pytest.approx(by["gt_action"]["ssim"] - by[reference]["ssim"])
    assert (run / "probes" / "fidelity.png").stat().st_size > 10_000
    assert data["provenance"]["checkpoints"]["stage3"]["steps"] == 3
    assert data["settings"]["images"] == str(run / "heldout" / "demos.h5")  # the held-out frames' own images


def test_copy_current_latent_distance_is_the_current_features_against_the_observed_future(probed):
    run, _, data = probed
    episodes, frames, horizon = _measured_frames(run)
    now = torch.stack([episodes[e].features[t].float() for e, t in frames])
    later = torch.stack([episodes[e].features[t + horizon].float() for e, t in frames])
    copy = next(c for c in data["conditions"] if c["condition"] == "copy_current")
    assert copy["latent_l1"] == pytest.approx(float((now - later).abs().mean(dim=(1, 2)).mean()), rel=1e-6)
    cosine = torch.nn.functional.cosine_similarity(now, later, dim=-1).mean(dim=1).mean()
    assert copy["latent_cosine"] == pytest.approx(float(cosine), rel=1e-6)
    one_step = torch.stack([episodes[e].features[t + 1].float() for e, t in frames])
    row = next(r for r in data["by_horizon"]["rows"] if r["n"] == 1)  # the same frames, against o_t+1
    assert row["latent_l1"]["copy_current"] == pytest.approx(float((now - one_step).abs().mean()), rel=1e-6)


def test_mean_future_is_the_training_demonstrations_mean_not_the_evaluation_frames(probed):
    run, _, data = probed
    episodes, frames, horizon = _measured_frames(run)
    run_dir, config = open_run(run)
    training = load_episodes(run_dir.root, config)
    train_futures = torch.cat([e.features[horizon:].float() for e in training])
    later = torch.stack([episodes[e].features[t + horizon].float() for e, t in frames])
    expected = float((train_futures.mean(dim=0) - later).abs().mean())
    evaluation_mean = torch.cat([e.features[horizon:].float() for e in episodes]).mean(dim=0)
    assert abs(expected - float((evaluation_mean - later).abs().mean())) > 1e-3  # the two means do differ here
    mean = next(c for c in data["conditions"] if c["condition"] == "mean_future")
    assert mean["latent_l1"] == pytest.approx(expected, rel=1e-5)
    assert data["training"]["demos"] == len(training) and data["training"]["frames"] == sum(e.length for e in training)


def test_the_horizon_row_at_n_equal_H_is_the_main_tables_row_on_the_same_frames(probed):
    _, _, data = probed
    rows = data["by_horizon"]["rows"]
    assert [r["n"] for r in rows] == [1, 4, 8] and all(r["frames"] == PROBED_FRAMES for r in rows)
    last, by = rows[-1], {c["condition"]: c for c in data["conditions"]}
    for condition in ("gt_action", "copy_current", "mean_future"):
        assert last["latent_l1"][condition] == pytest.approx(by[condition]["latent_l1"], rel=1e-9)
        assert last["latent_cosine"][condition] == pytest.approx(by[condition]["latent_cosine"], rel=1e-9)
    assert last["gt_minus_copy"]["latent_l1"] == pytest.approx(
        data["gt_action_vs_references"]["copy_current"]["latent_l1"]
    )
    for row in rows:
        difference = row["gt_minus_copy"]["latent_l1"]
        assert difference["mean"] == pytest.approx(row["latent_l1"]["gt_action"] - row["latent_l1"]["copy_current"])
        assert difference["low"] <= difference["mean"] <= difference["high"] and difference["n"] == PROBED_FRAMES


def test_horizons_are_the_paper_lengths_up_to_H_and_H_itself():
    assert horizons(16) == (1, 4, 8, 16) and horizons(8) == (1, 4, 8)
    assert horizons(10) == (1, 4, 8, 10) and horizons(2) == (1, 2) and horizons(1) == (1,)
    with pytest.raises(ValueError, match="^horizon must be"):
        horizons(0)


def test_mean_future_weights_every_future_frame_once_across_episodes_of_different_lengths():
    short = _episode("a", torch.arange(3, dtype=torch.float32).reshape(3, 1, 1).expand(3, 2, 2))
    long = _episode("b", 10 + torch.arange(5, dtype=torch.float32).reshape(5, 1, 1).expand(5, 2, 2))
    # n = 2: frames 2 of "a" and 2, 3, 4 of "b" -> (2 + 12 + 13 + 14) / 4
    assert torch.equal(mean_future([short, long], 2), torch.full((2, 2), 41 / 4))
    assert torch.equal(mean_future([short, long], 4), torch.full((2, 2), 14.0))  # "a" has no o_t+4
    with pytest.raises(ValueError, match="no training demonstration is longer than 5 steps"):
        mean_future([short, long], 5)


def test_the_report_section_renders_the_three_fidelity_tables_each_with_its_reading(probed):
    from eva_lab.run import RunDir
    from reports.blocks import FigureBlock, Report, TableBlock
    from reports.fidelity import fidelity_reading, fidelity_section, horizon_reading

    run, _, data = probed
    report = Report(RunDir(run))
    fidelity_section(report)
    tables = [block for block in report.blocks if isinstance(block, TableBlock)]
    assert len(tables) == 3 and all(table.reading.strip() for table in tables)
    main, change, by_horizon = tables
    assert [row[0] for row in main.rows] == [
        "Decoder ceiling D(E(o_t+H))",
        "Copy-current (I_f_hat = I_c)",
        "Training-set mean future",
        "GT-action imagination",
        "Stage 2 proposal imagination",
        "Stage 3 refined-action imagination",
    ]
    assert main.reading == fidelity_reading(data) and by_horizon.reading == horizon_reading(data)
    assert [row[0] for row in change.rows] == ["SSIM", "latent L1", "latent cosine"]
    assert [row[0] for row in by_horizon.rows] == ["1", "4", "8"]
    for table in tables:
        assert f"n = {PROBED_FRAMES} frames" in table.caption and "| seeds 0 |" in table.caption
        assert "| commit " in table.caption
    assert data["frames"]["source"] in main.caption and data["frames"]["source"] in by_horizon.caption
    assert report.missing == [] and any(isinstance(block, FigureBlock) for block in report.blocks)


def test_a_fidelity_result_without_the_horizon_table_stops_the_report_naming_the_file(probed, tmp_path):
    import shutil

    from eva_lab.run import RunDir
    from reports.blocks import Report
    from reports.fidelity import fidelity_section

    run, _, data = probed
    old = RunDir(tmp_path / "old")
    old.probes.mkdir(parents=True)
    shutil.copy(run / "probes" / "fidelity.png", old.probe_figure("fidelity"))
    data = {key: value for key, value in data.items() if key != "by_horizon"}
    old.probe_result("fidelity").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=r"fidelity\.json is not a complete fidelity probe result .*rerun"):
        fidelity_section(Report(old))
