"""``eva-lab record`` writes a rerun recording; read it back and count entities and rows."""

from __future__ import annotations

import os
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


def test_record_writes_every_stream_per_frame_and_per_decision(tmp_path, capsys):
    run = random_run(tmp_path / "tiny", "tiny")
    out = tmp_path / "rollout.rrd"
    assert record(run, episodes=2, out=out, task="reach-v3", k=4, max_steps=10) == 0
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
    for scalar in ("refinement_size", "consequence_error", "persistence_error"):
        assert rows[f"scalars/{scalar}"] == decisions, scalar
    assert rows["timings/total"] == decisions
    assert not any(entity.startswith("imagination/") for entity in rows)  # no decoder trained


def test_record_decodes_imagined_futures_when_the_run_has_a_decoder(tmp_path):
    from decoders import FeatureDecoder
    from eva_lab.model.checkpoint import save_checkpoint
    from eva_lab.run import RunDir

    run = RunDir(random_run(tmp_path / "tiny", "tiny"))
    config = run.config()
    save_checkpoint(run.checkpoint("decoder"), FeatureDecoder(config, width=8), config, metadata={"width": 8})
    out = tmp_path / "decoded.rrd"
    assert record(run.root, episodes=1, out=out, task="reach-v3", k=4, max_steps=8) == 0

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
