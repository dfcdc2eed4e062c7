"""``eva-lab record`` writes a rerun recording; read it back and count entities and rows."""

from __future__ import annotations

import os
import re
from collections import Counter

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest
from rerun.chunk import RrdReader

from dashboards.bench import random_run
from dashboards.cli import record


def rows_per_entity(path) -> Counter:
    rows: Counter = Counter()
    for chunk in RrdReader(path).stream().to_chunks():
        if not chunk.is_static:
            rows[chunk.entity_path.lstrip("/")] += chunk.num_rows
    return rows


def texts(path, entity: str) -> list[str]:
    """The TextLog lines of ``entity``, in the order they were logged."""
    lines = []
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.entity_path.lstrip("/") == entity and not chunk.is_static:
            lines += [row[0] for row in chunk.to_record_batch().column("TextLog:text").to_pylist()]
    return lines


def scalars(path, entity: str) -> list[float]:
    """The Scalars values of ``entity``, in the order they were logged."""
    values = []
    for chunk in RrdReader(path).stream().to_chunks():
        if chunk.entity_path.lstrip("/") == entity and not chunk.is_static:
            batch = chunk.to_record_batch()
            column = next(name for name in batch.schema.names if name.startswith("Scalars:"))
            values += [row[0] for row in batch.column(column).to_pylist()]
    return values


def test_record_writes_every_stream_per_frame_and_per_decision(tmp_path, capsys):
    run = random_run(tmp_path / "tiny", "tiny")
    out = tmp_path / "rollout.rrd"
    assert record(run, episodes=2, out=out, task="reach-v3", execute=4, max_steps=10) == 0
    assert "2 episode(s), 6 decisions" in capsys.readouterr().out

    rows = rows_per_entity(out)
    frames, decisions = 2 * (1 + 10), 2 * 3  # reset frame + 10 steps; decisions of 4, 4 and 2 actions
    for view in ("agentview", "eye_in_hand"):
        assert rows[f"camera/{view}"] == frames
    assert rows["world/ee"] == frames
    assert rows["episode"] == 2
    for entity in (
        "world/ee_path",
        "world/chunks/proposal",
        "world/chunks/refined",
        "actions/proposal",
        "actions/refined",
    ):
        assert rows[entity] == decisions, entity
    for scalar in ("refinement_size", "consequence_error", "persistence_error", "oracle_error", "oracle_persistence"):
        assert rows[f"scalars/{scalar}"] == decisions, scalar
    assert rows["scalars/substitution_change"] == 0  # the refiner read its own imagination
    assert rows["timings/total"] == decisions
    assert texts(out, "future") == ["imagined"] * decisions
    assert not any(entity.startswith("imagination/") for entity in rows)  # no decoder trained


def test_record_under_a_perturbation_records_what_the_perturbed_agent_saw(tmp_path, capsys):
    from dashboards.recorder import record_rollouts
    from eva_lab.loop import DecisionSettings

    run = random_run(tmp_path / "tiny", "tiny")
    out = tmp_path / "p.rrd"
    assert record(run, episodes=1, out=out, task="reach-v3", execute=4, max_steps=6, perturb="noise:2") == 0
    assert "1 episode(s) under noise:2, 2 decisions" in capsys.readouterr().out
    assert rows_per_entity(tmp_path / "p.rrd")["camera/agentview"] == 7
    settings = DecisionSettings(execute=4, refine=True)
    done = record_rollouts(run, tmp_path / "q.rrd", 1, "reach-v3", settings=settings, max_steps=6, perturbation="light")
    assert (done.perturbation, done.decisions) == ("light:1", 2)


def test_record_decodes_imagined_futures_when_the_run_has_a_decoder(tmp_path):
    from decoders import FeatureDecoder
    from eva_lab.model.checkpoint import save_checkpoint
    from eva_lab.run import RunDir

    run = RunDir(random_run(tmp_path / "tiny", "tiny"))
    config = run.config()
    save_checkpoint(run.checkpoint("decoder"), FeatureDecoder(config, width=8), config, metadata={"width": 8})
    out = tmp_path / "decoded.rrd"
    assert record(run.root, episodes=1, out=out, task="reach-v3", execute=4, max_steps=8) == 0

    rows = rows_per_entity(out)
    for name in ("proposal", "refined"):
        for view in config.vision.views:
            assert rows[f"imagination/{name}/{view}"] == 2


def test_dashboard_record_saves_what_was_watched(tmp_path):
    from dashboards.app import start

    out = tmp_path / "watched.rrd"
    app = start(random_run(tmp_path / "tiny", "tiny"), task="reach-v3", port=0, record=out)
    try:
        app.advance()
        app.advance()
    finally:
        app.close()

    rows = rows_per_entity(out)
    k = app.session.settings.execute
    assert rows["camera/agentview"] == 1 + 2 * k
    assert rows["scalars/consequence_error"] == rows["world/chunks/refined"] == 2


def test_record_rollouts_returns_what_it_wrote_and_writes_the_file_atomically(tmp_path, capsys, monkeypatch):
    from dashboards import recorder as recorder_module
    from dashboards.recorder import Recording, record_rollouts
    from eva_lab.loop import DecisionSettings

    run = random_run(tmp_path / "tiny", "tiny")
    out = tmp_path / "library.rrd"
    settings = DecisionSettings(mode="proposal", execute=4, rounds=2, refine=True)
    done = record_rollouts(run, out, episodes=1, task="reach-v3", settings=settings, max_steps=6)
    assert done == Recording(path=out, episodes=1, decisions=2, successes=0)
    assert capsys.readouterr().out == ""
    assert rows_per_entity(out)["world/chunks/refined"] == 2  # the refined chunk is recorded, the proposal executed
    assert sorted(p.name for p in tmp_path.iterdir()) == ["library.rrd", "tiny"]  # no temporary file left

    def fail(session, episodes, seed):
        raise RuntimeError("interrupted")

    monkeypatch.setattr(recorder_module, "_roll_out", fail)
    broken = tmp_path / "broken.rrd"
    with pytest.raises(RuntimeError, match="interrupted"):
        record_rollouts(run, broken, episodes=1, task="reach-v3", max_steps=6)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["library.rrd", "tiny"]  # nothing half-written
    with pytest.raises(ValueError, match="episodes must be a positive integer"):
        record_rollouts(run, broken, episodes=0)


def test_a_rejected_record_is_refused_before_any_work_and_leaves_no_file(tmp_path, monkeypatch):
    from dashboards import recorder as recorder_module
    from dashboards.recorder import record_rollouts
    from eva_lab.loop import DecisionSettings

    def work(*args, **kwargs):
        raise AssertionError("the agent was loaded before the inputs were checked")

    monkeypatch.setattr(recorder_module, "load_agent", work)
    run = random_run(tmp_path / "tiny", "tiny")
    out = tmp_path / "x.rrd"
    refused = [
        ("is a directory", {"out": tmp_path}),
        ("does not exist; create it first", {"out": tmp_path / "missing" / "x.rrd"}),
        ("is a directory", {"out": tmp_path / "tiny.rrd"}),
        ("ending in .rrd, got suffix '.txt'", {"out": tmp_path / "x.txt"}),
        ("K=9 exceeds the chunk horizon H=8", {"settings": DecisionSettings(execute=9)}),
        ("episodes must be a positive integer, got 0", {"episodes": 0}),
        ("seed must be an integer >= 0, got -1", {"seed": -1}),
        ("device must be a torch device", {"device": "bogus"}),
        ("unknown Meta-World task 'bogus'", {"task": "bogus"}),
        ("max_steps must be None", {"max_steps": 0}),
        ("no checkpoint at", {"checkpoint": "stage2"}),
    ]
    (tmp_path / "tiny.rrd").mkdir()
    for message, options in refused:
        with pytest.raises(ValueError, match=re.escape(message)):
            record_rollouts(run, **{"out": out, **options})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny", "tiny.rrd"]  # no .rrd, no temporary, no folder


def test_record_refuses_an_unwritable_folder(tmp_path, monkeypatch):
    from dashboards import recorder as recorder_module

    monkeypatch.setattr(recorder_module.os, "access", lambda path, mode: False)  # root may write anywhere
    with pytest.raises(ValueError, match="is not writable"):
        recorder_module.check_recording_path(tmp_path / "x.rrd")


def test_a_record_that_fails_while_opening_the_session_leaves_no_file(tmp_path, monkeypatch):
    from dashboards import recorder as recorder_module

    def broken(*args, **kwargs):
        raise ValueError("the environment cannot be built")

    run = random_run(tmp_path / "tiny", "tiny")
    monkeypatch.setattr(recorder_module, "session_on", broken)
    with pytest.raises(ValueError, match="cannot be built"):
        recorder_module.record_rollouts(run, tmp_path / "x.rrd", task="reach-v3")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny"]


def test_the_record_command_reports_a_bad_output_on_one_line(tmp_path, capsys):
    from eva_lab.cli import main

    run = random_run(tmp_path / "tiny", "tiny")
    assert main(["record", "--run", str(run), "--out", str(tmp_path), "--execute", "99"]) == 2
    err = capsys.readouterr().err
    assert "is a directory" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert main(["record", "--run", str(run), "--out", str(tmp_path / "x.rrd"), "--execute", "99"]) == 2
    assert "K=99 exceeds the chunk horizon H=8" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny"]


def test_a_recording_rerun_cannot_create_is_a_clear_error(tmp_path, monkeypatch):
    from dashboards.recorder import Recorder

    def cannot(stream, path):
        raise RuntimeError("Failed to create file: No space left on device")

    monkeypatch.setattr("rerun.RecordingStream.save", cannot)
    with pytest.raises(ValueError, match="cannot write the recording .*x.rrd: Failed to create file"):
        Recorder(tmp_path / "x.rrd", ("agentview",))
    assert list(tmp_path.iterdir()) == []


def test_record_with_a_substituted_future_writes_it_and_the_oracle_errors(tmp_path, capsys):
    from dashboards import recorder as recorder_module
    from dashboards.recorder import record_rollouts
    from eva_lab.loop import DecisionSettings

    run = random_run(tmp_path / "tiny", "tiny")
    out = tmp_path / "current.rrd"
    assert record(run, episodes=1, out=out, task="reach-v3", execute=4, max_steps=8, future="current") == 0
    assert "2 decisions, 0 successful, refiner reading the current future" in capsys.readouterr().out
    assert texts(out, "future") == ["current", "current"]
    rows = rows_per_entity(out)
    for scalar in ("oracle_error", "oracle_persistence", "substitution_change"):
        assert rows[f"scalars/{scalar}"] == 2, scalar

    seen = []
    on_decision = recorder_module.Recorder.on_decision

    def keep(recorder, episode, decision):
        seen.append(decision)
        on_decision(recorder, episode, decision)

    settings = DecisionSettings(execute=4, future="oracle")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(recorder_module.Recorder, "on_decision", keep)
        done = record_rollouts(run, tmp_path / "oracle.rrd", 1, "reach-v3", settings=settings, max_steps=8)
    assert (done.future, done.decisions) == ("oracle", 2)
    assert scalars(tmp_path / "oracle.rrd", "scalars/oracle_error") == pytest.approx([d.oracle_error for d in seen])
    assert all(d.oracle_error > 0 and d.true_future is not None for d in seen)
    with pytest.raises(ValueError, match="'mean' and 'shuffled' futures need the run's training features"):
        record_rollouts(run, tmp_path / "mean.rrd", 1, "reach-v3", settings=DecisionSettings(future="mean"))
    assert not (tmp_path / "mean.rrd").exists()
