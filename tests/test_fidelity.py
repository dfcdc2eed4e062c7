"""The latent-fidelity probe on a trained tiny run, and its metrics on known inputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from probes.common import paired_mean_difference
from probes.fidelity import (
    CONDITIONS,
    FidelityResult,
    frechet_distance,
    inception_status,
    kernel_distance,
    run_probe,
    selected_rows,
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


def test_paired_mean_difference_brackets_the_mean_change():
    a = np.linspace(0, 1, 50)
    change = paired_mean_difference(a, a + 0.1 + 0.01 * np.sin(np.arange(50)), n_boot=500)
    assert change["low"] <= change["mean"] <= change["high"] and change["mean"] == pytest.approx(0.1, abs=0.01)
    with pytest.raises(ValueError, match="paired values"):
        paired_mean_difference([1.0], [1.0, 2.0])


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


def test_fidelity_probe_decodes_four_conditions_against_the_future_frame(tiny_run, capsys):
    from eva_lab.run import RunDir

    result, path = run_probe(tiny_run, max_frames=12, examples=1, n_boot=200)
    assert capsys.readouterr().out == ""  # the library prints nothing; the command prints the table
    assert isinstance(result, FidelityResult) and path == RunDir(tiny_run).probe_result("fidelity")
    data = json.loads(path.read_text())
    assert [c["ssim"] for c in data["conditions"]] == [c.ssim for c in result.conditions]
    assert [c["condition"] for c in data["conditions"]] == list(CONDITIONS)
    assert data["horizon"] == 8 and data["frames"]["frames"] == 12
    for c in data["conditions"]:
        assert c["frames"] == 12 and c["images"] == 24  # two views per frame
        assert -1 <= c["ssim"] <= 1 and c["fd"] >= 0 and np.isfinite(c["kid"])
        assert (c["latent_l1"] is None) == (c["condition"] == "ceiling")
    by = {c["condition"]: c for c in data["conditions"]}
    assert by["ceiling"]["latent_cosine"] is None and 0 < by["gt_action"]["latent_l1"]
    assert data["metrics"]["fd_label"] == "FD (efficientnet-lite0 pooled)"
    available, _ = inception_status()
    assert all((c["inception_fid"] is not None) == available for c in data["conditions"])
    for change in data["stage2_to_stage3"].values():
        assert change["n"] == 12 and change["low"] <= change["mean"] <= change["high"]
    assert (tiny_run / "probes" / "fidelity.png").stat().st_size > 10_000
    assert data["provenance"]["checkpoints"]["stage3"]["steps"] == 3
