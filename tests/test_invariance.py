"""The action-invariance probe on a trained tiny run, and its assertion on a leaky world model."""

from __future__ import annotations

import json

import pytest
import torch

import eva_lab.model.world_model as world_model_module
from eva_lab.cli import main
from probes.invariance import COMPARISONS, derangement
from tests.fixtures_tiny_run import private_copy

HORIZON = 8  # the tiny preset's H


def _frames_with_full_chunk(run) -> int:
    """Frames of the held-out set (the probe's frames) with H expert actions ahead."""
    from eva_lab.data.demos import DemoFile

    with DemoFile(run / "heldout" / "demos.h5") as demos:
        return sum(max(0, demos.read(k, images=False).length - HORIZON) for k in demos.keys())


def test_derangement_moves_every_chunk():
    for n in (2, 3, 17):
        perm = derangement(n, torch.Generator().manual_seed(n))
        assert sorted(perm.tolist()) == list(range(n))
        assert (perm != torch.arange(n)).all()
    with pytest.raises(ValueError, match="at least 2 frames"):
        derangement(1, torch.Generator())


def test_c_t_is_bitwise_action_independent_on_the_trained_tiny_run(tiny_run, tmp_path, capsys):
    run = private_copy(tiny_run, tmp_path / "run")
    assert main(["probe", "invariance", "--run", str(run), "--assert"]) == 0
    printed = capsys.readouterr()
    assert "action invariance of c_t" in printed.out and "probe invariance: wrote" in printed.out
    assert printed.out.startswith("probe invariance: loading stage1, stage2 and the evaluation frames of")
    assert "invariance:   0%" in printed.err and "invariance: 100%" in printed.err, "progress from the start"
    assert "invariance violated" not in printed.err
    result = json.loads((run / "probes" / "invariance.json").read_text())
    assert [c["checkpoint"] for c in result["checkpoints"]] == ["stage1", "stage2"]
    assert result["frames"]["frames"] == _frames_with_full_chunk(run)
    assert result["frames"]["source"].startswith("held-out demonstrations (heldout/, seeds 500000+;")
    for checkpoint in result["checkpoints"]:
        assert [c["comparison"] for c in checkpoint["comparisons"]] == list(COMPARISONS)
        for c in checkpoint["comparisons"]:
            assert c["frames"] == result["frames"]["frames"]
            assert c["mean_abs_diff"] == 0.0 and c["max_abs_diff"] == 0.0 and c["differing_frames"] == 0
            assert c["cosine_min"] == pytest.approx(1.0, abs=1e-12)
            assert c["first_offender"] is None
    assert result["provenance"]["config"] == "tiny" and result["provenance"]["vision_encoder"] == "efficientnet-lite0"


def test_assert_names_the_first_offending_frame_of_a_leaky_world_model(tiny_run, tmp_path, monkeypatch, capsys):
    run = private_copy(tiny_run, tmp_path / "run")
    # Remove the visibility mask: every token, the current ones included, sees the actions.
    monkeypatch.setattr(
        world_model_module,
        "branch_visibility_mask",
        lambda sizes, visibility: torch.ones(sum(sizes), sum(sizes), dtype=torch.bool),
    )
    assert main(["probe", "invariance", "--run", str(run), "--checkpoints", "stage2", "--assert"]) == 1
    message = capsys.readouterr().err
    assert "invariance violated: c_t of stage2" in message
    assert "demo demo_0, t=0" in message and "expert vs dummy" in message
    result = json.loads((run / "probes" / "invariance.json").read_text())
    stats = result["checkpoints"][0]["comparisons"]
    assert all(c["differing_frames"] > 0 and c["max_abs_diff"] > 0 and c["cosine_min"] < 1.0 for c in stats)
    first = stats[0]["first_offender"]
    assert (first["demo_key"], first["t"], first["index"], first["comparison"]) == ("demo_0", 0, 0, "dummy")


def test_the_library_lists_absent_checkpoints_and_refuses_damaged_ones(tiny_run, tmp_path, capsys):
    from eva_lab.model.checkpoint import remove_checkpoint
    from eva_lab.run import RunDir
    from probes.invariance import InvarianceResult, run_probe

    run = private_copy(tiny_run, tmp_path / "run")
    stage1 = RunDir(run).checkpoint("stage1")
    remove_checkpoint(stage1)
    result, path = run_probe(run, checkpoints=("stage1", "stage2"))
    assert capsys.readouterr() == ("", "")
    assert isinstance(result, InvarianceResult) and path == RunDir(run).probe_result("invariance")
    assert result.missing_checkpoints == ["stage1"] and [c.checkpoint for c in result.checkpoints] == ["stage2"]
    assert result.first_offender is None
    assert json.loads(path.read_text())["missing_checkpoints"] == ["stage1"]
    stage2 = RunDir(run).checkpoint("stage2")
    stage2.write_bytes(b"not a safetensors file")  # damaged, not absent: never counted as missing
    with pytest.raises(ValueError, match=rf"{stage2}.*not a readable safetensors file"):
        run_probe(run, checkpoints=("stage2",))


def test_assert_refuses_before_measuring_when_a_checkpoint_it_must_check_is_missing(tiny_run, tmp_path, capsys):
    from eva_lab.model.checkpoint import remove_checkpoint
    from eva_lab.run import RunDir

    run = private_copy(tiny_run, tmp_path / "run")
    remove_checkpoint(RunDir(run).checkpoint("stage1"))
    assert main(["probe", "invariance", "--run", str(run), "--assert"]) == 2
    err = capsys.readouterr().err
    assert "--assert checks every named checkpoint, but stage1 is missing" in err and err.count("\n") == 1
    assert not RunDir(run).probe_result("invariance").exists()  # nothing measured, nothing written
    assert main(["probe", "invariance", "--run", str(run)]) == 0  # without --assert: measured, stage1 listed
    assert "missing checkpoints: stage1" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("arguments", "field"),
    [({"seed": -1}, "seed"), ({"batch_size": 0}, "batch_size"), ({"checkpoints": ("stage1", "")}, "checkpoints")],
)
def test_invariance_probe_names_the_bad_argument_and_its_value(tiny_run, arguments, field):
    from probes.invariance import run_probe

    value = next(iter(arguments.values()))
    value = value[-1] if isinstance(value, tuple) else value
    with pytest.raises(ValueError, match=rf"^{field} must be .*, got {value!r}$"):
        run_probe(tiny_run, **arguments)
    with pytest.raises(ValueError, match=r"checkpoints must be a non-empty sequence"):
        run_probe(tiny_run, checkpoints=())
