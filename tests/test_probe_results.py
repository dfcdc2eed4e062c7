"""Probe results are never replaced silently: a result of other settings is kept beside the new one."""

from __future__ import annotations

import inspect
import json
import re
import sys
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from eva_lab.model.checkpoint import save_state_dict
from eva_lab.run import RunDir
from probes.common import FORMAT, write_result
from probes.front_door import front_door


def _kept(run: RunDir) -> list:
    return sorted(run.probes.glob("linear.json.replaced-*"))


def test_a_result_of_other_settings_is_kept_beside_and_named_by_the_new_one(tmp_path):
    run = RunDir(tmp_path / "run")
    first = {"settings": {"tasks": ["reach-v3", "push-v3"], "episodes": 2}, "accuracy": 0.5}
    path = write_result(run, "linear", first)
    assert json.loads(path.read_text()) == {"format": FORMAT, "probe": "linear", **first}

    again = {"settings": {"tasks": ["push-v3", "reach-v3"], "episodes": 2}, "accuracy": 0.6}
    write_result(run, "linear", again)  # the same request (tasks a set), measured again: replaced in place
    assert not _kept(run) and json.loads(path.read_text())["accuracy"] == 0.6 and "replaces" not in path.read_text()

    other = {"settings": {"tasks": ["reach-v3"], "episodes": 2, "split": "validation"}, "accuracy": 0.9}
    write_result(run, "linear", other)
    (kept,) = _kept(run)
    assert json.loads(kept.read_text()) == {"format": FORMAT, "probe": "linear", **again}
    stored = json.loads(path.read_text())
    assert stored["accuracy"] == 0.9 and stored["replaces"] == {"file": kept.name, "settings": ["split", "tasks"]}


def test_a_file_that_is_no_probe_result_is_simply_replaced(tmp_path):
    run = RunDir(tmp_path / "run")
    run.probes.mkdir(parents=True)
    run.probe_result("linear").write_text("not json")
    write_result(run, "linear", {"settings": {"episodes": 1}})
    assert not _kept(run) and json.loads(run.probe_result("linear").read_text())["settings"] == {"episodes": 1}


# -- a probe command's request: reused on a match, its own file otherwise, --overwrite keeps the old ----------------


def _fake_probe(calls: list):
    """A probe command that counts its measurements, prints a table line and writes its result."""

    def command(run: Path, frames: int = 2, seed: int = 0, workers: int = 1) -> int:
        """A fake probe.

        Args:
            run: The run directory.
            frames: Frames measured.
            seed: Seed.
            workers: Processes.
        """
        calls.append(frames)
        RunDir(run).probes.mkdir(exist_ok=True)
        RunDir(run).probe_figure("linear").write_text(f"figure of {frames} frames")
        result = {"settings": {"frames": frames}, "value": len(calls), "figure": "linear.png"}
        path = write_result(RunDir(run), "linear", result)
        print(f"| frames {frames} | value {len(calls)} |")
        print(f"probe linear: wrote {path}")
        print("\rlinear:   0%|\rlinear: 100%|", file=sys.stderr)  # a progress bar: not kept
        if seed:
            print(f"violated at seed {seed}", file=sys.stderr)
        return 1 if seed else 0

    return front_door("linear", command)


def _run(tmp_path) -> RunDir:
    run = RunDir(tmp_path / "run")
    run.root.mkdir()
    run.normalization.write_text('{"mean": 0}')
    return run


def _stored(run: RunDir) -> dict[str, dict]:
    return {path.name: json.loads(path.read_text()) for path in run.probes.glob("linear*.json")}


def test_a_matching_request_is_reused_without_measuring(tmp_path, capsys):
    run, calls = _run(tmp_path), []
    probe = _fake_probe(calls)
    assert probe(run=run.root, seed=1) == 1
    first = capsys.readouterr().out
    assert probe(run=run.root, seed=1, workers=2) == 1  # workers do not change a result; the exit status is kept
    again, errors = capsys.readouterr()
    assert calls == [2] and errors == "violated at seed 1\n"
    assert again.startswith(first) and "probe linear: reused" in again and "--overwrite" in again
    (record,) = _stored(run).values()
    assert record["request"]["settings"] == {"frames": 2, "seed": 1} and record["exit_status"] == 1


def test_a_differing_request_writes_its_own_file_and_keeps_the_first(tmp_path, capsys):
    run, calls = _run(tmp_path), []
    probe = _fake_probe(calls)
    probe(run=run.root)
    probe(run=run.root, frames=5)
    stored = _stored(run)
    assert calls == [2, 5] and len(stored) == 2 and stored["linear.json"]["settings"] == {"frames": 2}
    (other,) = (name for name in stored if name != "linear.json")
    assert re.fullmatch(r"linear-[0-9a-f]{10}\.json", other) and stored[other]["settings"] == {"frames": 5}
    figure = stored[other]["figure"]  # its figure is its own: the report's is not drawn over
    assert figure == other.replace(".json", ".png") and stored["linear.json"]["figure"] == "linear.png"
    assert (run.probes / figure).read_text() == "figure of 5 frames"
    assert run.probe_figure("linear").read_text() == "figure of 2 frames"
    assert run.probe_results("linear") == [run.probe_result("linear"), run.probes / other]
    probe(run=run.root)
    probe(run=run.root, frames=5)
    assert calls == [2, 5] and capsys.readouterr().out.count("reused") == 2


def test_the_default_request_takes_the_reports_file_and_moves_another_to_its_own(tmp_path):
    run, calls = _run(tmp_path), []
    probe = _fake_probe(calls)
    probe(run=run.root, frames=5)  # while there is none, the first result is the one the report reads
    assert _stored(run)["linear.json"]["settings"] == {"frames": 5}
    probe(run=run.root)
    stored = _stored(run)
    assert stored["linear.json"]["settings"] == {"frames": 2} and len(stored) == 2
    (moved,) = (record for name, record in stored.items() if name != "linear.json")
    assert (run.probes / moved["figure"]).read_text() == "figure of 5 frames"  # its figure moved with it
    assert run.probe_figure("linear").read_text() == "figure of 2 frames"
    probe(run=run.root, frames=5)
    assert calls == [5, 2] and not list(run.probes.glob("*.replaced-*"))


def test_overwrite_measures_again_and_keeps_the_old_file_beside(tmp_path):
    run, calls = _run(tmp_path), []
    probe = _fake_probe(calls)
    probe(run=run.root)
    probe(run=run.root, overwrite=True)
    (kept,) = run.probes.glob("linear.json.replaced-*")
    assert calls == [2, 2] and json.loads(kept.read_text())["value"] == 1 and _stored(run)["linear.json"]["value"] == 2


def test_a_result_whose_inputs_changed_is_measured_again(tmp_path, capsys):
    run, calls = _run(tmp_path), []
    probe = _fake_probe(calls)
    probe(run=run.root)
    run.normalization.write_text('{"mean": 1}')
    probe(run=run.root)
    (kept,) = run.probes.glob("linear.json.replaced-*")
    assert calls == [2, 2] and "normalization.json" in capsys.readouterr().out
    assert json.loads(kept.read_text())["request"]["inputs"] != _stored(run)["linear.json"]["request"]["inputs"]


def test_a_request_that_fails_before_writing_moves_nothing(tmp_path):
    run, calls = _run(tmp_path), []
    _fake_probe(calls)(run=run.root, frames=5)

    def failing(run: Path, frames: int = 2) -> int:
        raise ValueError("bad input")

    with pytest.raises(ValueError, match="bad input"):
        front_door("linear", failing)(run=run.root)
    assert list(_stored(run)) == ["linear.json"] and _stored(run)["linear.json"]["settings"] == {"frames": 5}


def test_every_probe_command_takes_overwrite_and_keeps_its_flags():
    from eva_lab.cli import member
    from probes.cli import COMMANDS, invariance

    for name, target in COMMANDS.items():
        parameters = inspect.signature(member("probe", name, target)).parameters
        assert parameters["overwrite"].default is False and "run" in parameters, name
    door = inspect.signature(COMMANDS["invariance"]).parameters
    assert list(door) == [*inspect.signature(invariance).parameters, "overwrite"]


def test_the_probe_command_reuses_through_the_dispatcher_and_recomputes_with_overwrite(tmp_path, monkeypatch, capsys):
    import probes.heatmap
    from eva_lab.cli import main

    run, calls = _run(tmp_path), []

    def measure(run_dir, **settings):
        calls.append(settings)
        result = SimpleNamespace(settings={"images": settings["frames"]}, representations=[])
        return result, write_result(RunDir(run_dir), "heatmap", {"settings": settings})

    monkeypatch.setattr(probes.heatmap, "run_probe", measure)
    argv = ["probe", "heatmap", "--run", str(run.root), "--frames", "3"]
    assert main(argv) == 0 and main(argv) == 0
    out = capsys.readouterr().out
    assert len(calls) == 1 and out.count("probe heatmap: reused") == 1
    assert out.count("activation mass on robot + objects (3 images)") == 2  # the table, and again when reused
    assert main([*argv, "--overwrite"]) == 0 and len(calls) == 2
    assert len(list(run.probes.glob("heatmap.json.replaced-*"))) == 1


# -- what a request counts as its inputs: the decoder a decoding probe reads, the feature cache ----------------------


def _probe_of(name: str, calls: list, decodes: bool):
    """A probe command that counts its measurements; with ``decodes`` it has the decoding probes' flag."""

    def measure(run: Path) -> int:
        calls.append(name)
        write_result(RunDir(run), name, {"settings": {}, "value": len(calls)})
        return 0

    def decoding(run: Path, decoder_cache: Path | None = None) -> int:
        """A decoding probe."""
        return measure(run)

    def plain(run: Path) -> int:
        """A probe that decodes nothing."""
        return measure(run)

    return front_door(name, decoding if decodes else plain)


def _request_inputs(run: RunDir, probe: str) -> dict:
    return json.loads(run.probe_result(probe).read_text())["request"]["inputs"]


def _recorded_decoder(run: RunDir, probe: str) -> str:
    return _request_inputs(run, probe)["decoder"]


def _save_decoder(run: RunDir, value: float) -> None:
    save_state_dict(run.decoder, {"weight": torch.full((2,), value)})


def test_another_decoder_makes_a_decoding_probe_measure_again_and_a_plain_one_reuse(tmp_path, capsys):
    run, calls = _run(tmp_path), []
    decoding, plain = _probe_of("fidelity", calls, decodes=True), _probe_of("invariance", calls, decodes=False)
    _save_decoder(run, 0.0)
    decoding(run=run.root)
    plain(run=run.root)
    recorded, plain_inputs = _recorded_decoder(run, "fidelity"), _request_inputs(run, "invariance")
    assert recorded.startswith("run ") and "decoder" not in plain_inputs and "features" in plain_inputs
    _save_decoder(run, 0.0)  # saved again, the same tensors: the same decoder
    decoding(run=run.root)
    assert calls == ["fidelity", "invariance"]
    _save_decoder(run, 1.0)
    decoding(run=run.root)
    plain(run=run.root)
    (kept,) = run.probes.glob("fidelity.json.replaced-*")
    assert calls == ["fidelity", "invariance", "fidelity"] and "decoder was run" in " ".join(
        capsys.readouterr().out.split()
    )
    assert (
        json.loads(kept.read_text())["request"]["inputs"]["decoder"] == recorded != _recorded_decoder(run, "fidelity")
    )


def test_the_cached_decoder_of_the_runs_encoder_is_a_decoding_probes_input(tmp_path):
    from decoders.cache import CacheEntry, DecoderKey
    from eva_lab.config import preset
    from probes.common import decoder_identity

    run = _run(tmp_path)
    config = preset("tiny")
    run.config_path.write_text(config.to_json())
    cache = tmp_path / "cache"
    assert decoder_identity(run, cache) is None
    decoder = CacheEntry(cache, DecoderKey.of(config)).decoder
    decoder.parent.mkdir(parents=True)
    save_state_dict(decoder, {"weight": torch.zeros(2)})
    cached = decoder_identity(run, cache)
    assert cached is not None and cached.startswith("cache ") and decoder_identity(run, tmp_path / "other") is None
    _save_decoder(run, 0.0)  # the run's own comes first, as decoders.cache.find_decoder chooses
    assert decoder_identity(run, cache).startswith("run ")


def test_re_encoded_features_make_a_probe_measure_again(tmp_path, capsys):
    from eva_lab.config import preset

    run, calls = _run(tmp_path), []
    config = preset("tiny")
    run.config_path.write_text(config.to_json())
    probe = _probe_of("invariance", calls, decodes=False)
    vision = run.heldout.vision_features(config.vision.encoder, config.vision.resolution)
    vision.parent.mkdir(parents=True)
    vision.write_bytes(b"features")
    probe(run=run.root)
    recorded = _request_inputs(run, "invariance")["features"]
    assert recorded.startswith(f"heldout/features/{config.vision.encoder}-")
    probe(run=run.root)
    assert calls == ["invariance"]
    vision.write_bytes(b"features of another encode")
    probe(run=run.root)
    (kept,) = run.probes.glob("invariance.json.replaced-*")
    assert calls == ["invariance", "invariance"] and "features was" in " ".join(capsys.readouterr().out.split())
    assert json.loads(kept.read_text())["request"]["inputs"]["features"] == recorded


def test_an_input_a_stored_result_does_not_record_is_not_compared(tmp_path):
    run, calls = _run(tmp_path), []
    probe = _probe_of("fidelity", calls, decodes=True)
    probe(run=run.root)
    path = run.probe_result("fidelity")
    record = json.loads(path.read_text())
    del record["request"]["inputs"]["decoder"]  # a result made before the decoder was counted
    path.write_text(json.dumps(record))
    _save_decoder(run, 1.0)
    probe(run=run.root)
    assert calls == ["fidelity"]


def test_a_moved_result_takes_the_figures_it_names_at_any_depth(tmp_path):
    run, calls = _run(tmp_path), []

    def command(run: Path, frames: int = 2) -> int:
        """A probe naming its figures inside objects, as verify does."""
        calls.append(frames)
        RunDir(run).probes.mkdir(exist_ok=True)
        for name in ("verify_consequence", "verify_worst"):
            RunDir(run).probe_figure(name).write_text(f"{name} of {frames} frames")
        parts = {"anatomy": {"worst_figure": "verify_worst.png"}, "frames": [frames]}
        write_result(RunDir(run), "verify", {"parts": parts, "figures": {"consequence": "verify_consequence.png"}})
        return 0

    probe = front_door("verify", command)
    probe(run=run.root, frames=5)  # while there is none, the report's file
    probe(run=run.root)  # the default request: the first result moves to its own file, with its figures
    (moved,) = (path for path in run.probe_results("verify") if path != run.probe_result("verify"))
    key = moved.stem.removeprefix("verify-")
    record = json.loads(moved.read_text())
    assert record["figures"] == {"consequence": f"verify_consequence-{key}.png"}
    assert record["parts"] == {"anatomy": {"worst_figure": f"verify_worst-{key}.png"}, "frames": [5]}
    for name in ("verify_consequence", "verify_worst"):
        assert (run.probes / f"{name}-{key}.png").read_text() == f"{name} of 5 frames"
        assert run.probe_figure(name).read_text() == f"{name} of 2 frames"
    assert calls == [5, 2] and json.loads(run.probe_result("verify").read_text())["figures"] == {
        "consequence": "verify_consequence.png"
    }


# -- the report lists the run's other stored results ----------------------------------------------------------------


def _stored_result(run: RunDir, name: str, probe: str, settings: dict, **fields) -> None:
    record = {"format": FORMAT, "probe": probe, "request": {"settings": settings, "inputs": {}}, **fields}
    (run.probes / name).write_text(json.dumps(record))


def test_the_report_lists_every_other_stored_result_with_the_settings_that_differ(tmp_path):
    from reports.blocks import Report, TableBlock
    from reports.build import SECTIONS
    from reports.stored import stored_section

    run = _run(tmp_path)
    report = Report(run)
    stored_section(report)
    assert report.blocks == []  # nothing stored: no section
    run.probes.mkdir()
    _stored_result(run, "linear.json", "linear", {"frames": 2, "seed": 0})
    made = {"created": "2026-01-01T00:00:00+00:00", "commit": "0123456789abcdef"}
    _stored_result(run, "linear-0123456789.json", "linear", {"frames": 5, "seed": 0}, provenance=made)
    _stored_result(run, "dream-abcdef0123.json", "dream", {"chains": 3}, complete=False)
    (run.probes / "fidelity-0000000000.json").write_text("not json")
    (run.probes / "linear.json.replaced-20260101T000000Z").write_text("{}")  # superseded: not listed
    (run.probes / "linear-notakey.json").write_text("{}")  # no request's file
    stored_section(report)
    (table,) = (block for block in report.blocks if isinstance(block, TableBlock))
    assert table.rows == [
        ["dream", "probes/dream-abcdef0123.json", "partial", "unknown at unknown", "chains=3 (the report shows none)"],
        ["fidelity", "probes/fidelity-0000000000.json", "not a probe result", "", ""],
        [
            "linear",
            "probes/linear-0123456789.json",
            "complete",
            f"{made['created']} at 0123456789ab",
            "frames=5 (report: 2)",
        ],
    ]
    assert table.reading.startswith("3 stored result(s) of 3 probe(s) (dream, fidelity, linear)")
    assert "1 file(s) named like a result hold none" in table.reading and stored_section in SECTIONS
