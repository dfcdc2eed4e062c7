"""Episode videos from the recorder (``eva-lab record --mp4``) and the dashboard's "Save episode as mp4"."""

from __future__ import annotations

import numpy as np
import pytest

from dashboards.bench import random_run
from dashboards.video import read_video


def test_record_mp4_writes_every_episode_with_one_frame_per_step(tmp_path, capsys):
    from dashboards.cli import record

    run, videos = random_run(tmp_path / "tiny", "tiny"), tmp_path / "videos"
    videos.mkdir()
    assert record(run, episodes=2, out=tmp_path / "r.rrd", task="reach-v3", execute=4, max_steps=10, mp4=videos) == 0
    written = sorted(videos.glob("*.mp4"))
    assert [p.name for p in written] == ["reach-v3_1000000.mp4", "reach-v3_1000001.mp4"]
    assert all(len(read_video(p)) == 1 + 10 for p in written)
    assert f"wrote {written[0]}" in capsys.readouterr().out


def test_record_mp4_refuses_a_missing_folder_before_any_work(tmp_path):
    from dashboards.recorder import record_rollouts

    with pytest.raises(ValueError, match="--mp4"):  # refused before the run is even read
        record_rollouts(tmp_path / "no-run", tmp_path / "r.rrd", mp4=tmp_path / "nowhere")
    assert not (tmp_path / "r.rrd").exists()


@pytest.mark.slow  # MuJoCo episodes through the dashboard's session
def test_the_dashboard_saves_the_episode_on_screen_inside_the_run(tmp_path):
    from dashboards.app import start
    from eva_lab.run import RunDir

    run = random_run(tmp_path / "tiny", "tiny")
    app = start(run, task="reach-v3", port=0)
    try:
        app.advance()
        app.advance()
        path = app.save_video()
        episode = app.session.episode
    finally:
        app.close()
    assert RunDir(run).inside(path) and path.parent == RunDir(run).root / "videos"
    frames = read_video(path)
    steps = 1 + 2 * app.session.settings.execute
    assert len(frames) == len(episode.frames) == steps
    side = episode.frames[0].images["agentview"].shape[0]
    for t in (0, steps - 1):  # the camera panel is the rendered frame, within codec tolerance
        shown = frames[t][:side, :side].astype(int)
        assert np.abs(shown - episode.frames[t].images["agentview"].astype(int)).mean() < 8
