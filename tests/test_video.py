"""Episode videos: the composer, the mp4 writer read back through OpenCV, and ``eva-lab eval --videos`` on stand-ins.

Filming must never change an episode (the same outcomes and the same result file with and without
videos), and every video the evaluation lists must lie inside the run.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

import dashboards.video as video_module
from dashboards.video import COLUMNS, Shot, Tape, film, read_video, tape_of_events, write_video
from eva_lab.eval.rollout import RolloutSettings, run_episodes
from tests.stand_ins import VIEWS, SignAgent, StandInEnv
from tests.test_fast_eval_report import solved, stand_in_env

GRID, WIDTH, HORIZON = 2, 6, 3


def smooth_frames(count: int, size: int = 32) -> list[np.ndarray]:
    """Gradients that shift with the frame index (what a codec reproduces closely)."""
    ramp = np.linspace(0, 200, size)
    return [
        np.stack([np.add.outer(ramp, ramp) / 2 + 5 * i, np.tile(ramp, (size, 1)), np.full((size, size), 90.0)], -1)
        .clip(0, 255)
        .astype(np.uint8)
        for i in range(count)
    ]


def fake_decoder(features: torch.Tensor) -> torch.Tensor:
    """``(B, N, d)`` -> ``(B, views, 3, 16, 16)``: each view filled with the mean of its features' first channel."""
    per_view = features[..., 0].reshape(features.shape[0], len(VIEWS), -1).mean(-1).sigmoid()
    return per_view[:, :, None, None, None].expand(-1, -1, 3, 16, 16)


def tape(steps: int = 7, with_future: bool = True) -> Tape:
    """An episode of ``steps`` steps with a decision every 2 steps, features and (optionally) imaginations."""
    generator = torch.Generator().manual_seed(0)
    frames = {t: {view: image for view in VIEWS} for t, image in enumerate(smooth_frames(steps + 1, 16))}
    shots = [
        Shot(
            t,
            i,
            torch.randn(len(VIEWS) * GRID * GRID, WIDTH, generator=generator),
            torch.randn(len(VIEWS) * GRID * GRID, WIDTH, generator=generator) if with_future else None,
            0.1 * i,
        )
        for i, t in enumerate(range(0, steps, 2))
    ]
    return Tape("reach-v3", VIEWS, HORIZON, frames, {t: t == steps for t in range(steps + 1)}, shots)


def filmed_frames(steps: int, every: int) -> int:
    """Frames of a video of ``steps`` steps, one every ``every`` steps from step 0, and the last step's."""
    return steps // every + 1 + (steps % every > 0)


def test_a_written_video_decodes_to_its_frame_count_size_and_first_frame(tmp_path):
    frames = film(tape(), fake_decoder, size=32)
    video = write_video(tmp_path / "episode.mp4", frames)
    back = read_video(video.path)
    assert len(back) == len(frames) == video.frames == 8
    assert back[0].shape == frames[0].shape == (video.height, video.width, 3)
    assert video.codec in ("avc1", "mp4v")
    error = np.abs(back[0].astype(int) - frames[0].astype(int))
    assert error.mean() < 6, error.mean()  # codec tolerance: lossy, but the same picture
    assert not list(tmp_path.glob(".*"))  # nothing but the video is left in the folder


def test_a_video_is_h264_yuv420p_with_its_index_first_where_an_encoder_is_installed(tmp_path):
    av = pytest.importorskip("av", reason="PyAV (the H.264 encoder) is not installed")
    if video_module._h264_encoder() is None:
        pytest.skip(f"PyAV {av.__version__}'s FFmpeg has none of {video_module.H264_ENCODERS}")
    frames = [frame[:-1, :-3] for frame in film(tape(), fake_decoder, size=32)]  # odd height and width
    video = write_video(tmp_path / "episode.mp4", frames)
    assert video.codec == "avc1" and (video.height, video.width) == (frames[0].shape[0] + 1, frames[0].shape[1] + 1)
    with av.open(str(video.path)) as container:
        stream = container.streams.video[0]
        assert (stream.codec_context.name, stream.codec_context.pix_fmt) == ("h264", "yuv420p")
        decoded = [frame.to_ndarray(format="rgb24") for frame in container.decode(stream)]
        profile = bytes(stream.codec_context.extradata)[1:4].hex().upper()
    assert len(decoded) == len(frames) and decoded[0].shape == (video.height, video.width, 3)
    error = np.abs(decoded[0][:-1, :-1].astype(int) - frames[0].astype(int))
    assert error.mean() < 6, error.mean()
    assert video.mime == f'video/mp4; codecs="avc1.{profile}"'
    data = video.path.read_bytes()
    assert data.index(b"moov") < data.index(b"mdat")  # +faststart: a browser starts playing before the end


def test_without_an_h264_encoder_the_video_falls_back_to_opencv(tmp_path, monkeypatch):
    monkeypatch.setattr(video_module, "_h264_encoder", lambda: None)
    frames = film(tape(), fake_decoder, size=32)
    video = write_video(tmp_path / "episode.mp4", frames)
    back = read_video(video.path)
    assert len(back) == len(frames) and video.codec in video_module.CODECS
    assert video.mime == (video_module.MP4V_MIME if video.codec == "mp4v" else "video/mp4")
    assert np.abs(back[0].astype(int) - frames[0].astype(int)).mean() < 6
    assert not list(tmp_path.glob(".*"))


def test_the_h264_mime_type_reads_profile_and_level_from_either_header_form():
    sps = bytes.fromhex("6764001FACD9")
    assert video_module.h264_mime(b"\x00\x00\x00\x01" + sps) == 'video/mp4; codecs="avc1.64001F"'
    assert video_module.h264_mime(bytes.fromhex("0142C01EFFE1")) == 'video/mp4; codecs="avc1.42C01E"'
    assert video_module.h264_mime(b"") == "video/mp4"


def test_each_frame_shows_the_real_frame_h_steps_after_its_decision_once_the_episode_reached_it():
    recorded = tape()
    frames = film(recorded, fake_decoder)
    side = 16
    later = slice(3 * side, 4 * side)  # the "real t+H" column
    for t, frame in enumerate(frames):
        decided = recorded.shot_at(t).t
        target = decided + HORIZON
        if target in recorded.frames:
            assert np.array_equal(frame[:side, later], recorded.frames[target][VIEWS[0]])
        else:
            assert not np.array_equal(frame[:side, later], recorded.frames[len(frames) - 1][VIEWS[0]])
    assert len(COLUMNS) == 4 and frames[0].shape[1] == 4 * side


def test_the_imagination_panel_is_the_decoded_imagination_of_the_chunk_in_force():
    from dashboards.futures import decode

    recorded = tape()
    frames = film(recorded, fake_decoder)
    side = 16
    for t in (0, 3, 6):
        shot = recorded.shot_at(t)
        decoded = decode(fake_decoder, {"x": shot.imagined}, VIEWS)["x"]
        for row, view in enumerate(VIEWS):
            assert np.array_equal(frames[t][row * side : (row + 1) * side, 2 * side : 3 * side], decoded[view])
    without = film(tape(with_future=False), fake_decoder)
    assert not np.array_equal(without[0][:side, 2 * side : 3 * side], frames[0][:side, 2 * side : 3 * side])


def test_write_video_refuses_other_suffixes_and_mixed_shapes(tmp_path):
    frames = smooth_frames(2)
    with pytest.raises(ValueError, match=r"\.mp4"):
        write_video(tmp_path / "x.avi", frames)
    with pytest.raises(ValueError, match="one shape"):
        write_video(tmp_path / "x.mp4", [frames[0], frames[1][:16]])
    assert not list(tmp_path.iterdir())


def test_filming_an_episode_never_changes_its_outcome(tmp_path):
    """The same episodes with and without the film observing them (every step rendered, the mp4s written)."""
    from dashboards.films import EpisodeFilm

    settings = RolloutSettings(mode="refined", execute=4, max_steps=8)
    plan = [("reach-v3", i) for i in range(4)]
    factories = (SignAgent, stand_in_env)
    plain = run_episodes(plan, settings, *factories, progress=False)
    reel = EpisodeFilm(lambda task, i: tmp_path / f"{task}_{i}.mp4", VIEWS, SignAgent.horizon, size=16)
    written = []
    filmed = run_episodes(
        plan,
        settings,
        *factories,
        progress=False,
        observer=reel.observe,
        render_frames=True,
        on_result=lambda r: written.append(reel.finish(r.task, r.episode, r.seed)),
    )
    keep = ("task", "episode", "seed", "success", "steps", "decisions", "refinement", "change")
    assert [{k: getattr(e, k) for k in keep} for e in filmed] == [{k: getattr(e, k) for k in keep} for e in plain]
    assert [w["frames"] for w in written] == [e.steps + 1 for e in plain]
    assert [len(read_video(tmp_path / w["file"])) for w in written] == [e.steps + 1 for e in plain]


def test_a_tape_of_events_needs_its_filmed_steps_rendered():
    from eva_lab.loop import DecisionLoop, DecisionSettings

    env = StandInEnv("reach-v3", lambda seed, t, action: False)
    loop = DecisionLoop(SignAgent(), env, DecisionSettings(execute=4))
    loop.reset(1)
    events = [loop.step()]
    with pytest.raises(ValueError, match="needs step 1 rendered"):
        tape_of_events("reach-v3", VIEWS, 8, events)
    with pytest.raises(ValueError, match="needs step 2 rendered .*render_frames=2"):
        tape_of_events("reach-v3", VIEWS, 8, events, every=2)
    assert list(tape_of_events("reach-v3", VIEWS, 8, events, every=4).frames) == [0, 4]


def counting(renders: list[int]):
    """An environment factory of stand-ins that append the step of every render (``observe``) to ``renders``."""

    def make(task, **kwargs):
        env = stand_in_env(task, **kwargs)
        observe = env.observe

        def counted():
            renders.append(env.t)
            return observe()

        env.observe = counted
        return env

    return make


def test_filming_every_other_step_renders_those_steps_and_the_last_once():
    """``render_frames=2`` renders the even steps and the episode's last (an odd step where it was solved) once;
    the outcomes are the unfilmed ones and the tape films exactly those steps."""
    renders: list[int] = []
    counting_env = counting(renders)
    settings = RolloutSettings(mode="refined", execute=4, max_steps=8)
    plan = [("reach-v3", i) for i in range(4)]
    plain = run_episodes(plan, settings, SignAgent, stand_in_env, progress=False)
    events: list = []
    filmed = run_episodes(
        plan, settings, SignAgent, counting_env, observer=events.append, render_frames=2, progress=False
    )
    keep = ("success", "steps", "decisions", "refinement", "change")
    assert [[getattr(e, k) for k in keep] for e in filmed] == [[getattr(e, k) for k in keep] for e in plain]
    wanted = [t for e in filmed for t in sorted({*range(0, e.steps + 1, 2), e.steps})]
    assert renders == wanted and {e.steps for e in filmed} == {1, 8}  # solved at the first step, or timed out
    for episode in filmed:
        own = [e for e in events if e.seed == episode.seed]
        reel = tape_of_events(episode.task, VIEWS, 8, own, every=2)
        assert list(reel.frames) == sorted({*range(0, episode.steps + 1, 2), episode.steps})
        assert len(film(reel)) == filmed_frames(episode.steps, 2) and reel.success[episode.steps] == episode.success


def test_the_frame_stride_divides_k_and_h_or_is_refused():
    from eva_lab.eval.request import EvalRequest
    from eva_lab.eval.videos import FRAME_EVERY, frame_every

    assert frame_every(None, 8, 16) == FRAME_EVERY == 2 and frame_every(None, 5, 16) == frame_every(None, 8, 5) == 1
    assert frame_every(4, 8, 16) == 4 and frame_every(1, 5, 7) == 1
    with pytest.raises(ValueError, match="video_every 3 must divide K = 6 and H = 16"):
        frame_every(3, 6, 16)
    with pytest.raises(ValueError, match="video_every 3 must divide execute"):
        EvalRequest(videos=1, execute=8, video_every=3)
    with pytest.raises(ValueError, match="video_every"):
        EvalRequest(videos=1, video_every=0)


# -- eva-lab eval --videos -------------------------------------------------------------------------
@pytest.fixture
def stand_in_eval(tmp_path, monkeypatch):
    """``run_evaluation`` on a synthetic run with the stand-in environment and agent, no decoder."""
    import eva_lab.eval.evaluate as evaluate
    from eva_lab.agent import EvaAgent
    from tests.test_evaluate import make_run

    monkeypatch.setenv("EVA_LAB_DECODER_CACHE", "off")
    monkeypatch.setattr(evaluate, "make_env", stand_in_env)
    monkeypatch.setattr(EvaAgent, "from_run", lambda *args, **kwargs: SignAgent())
    torch.manual_seed(0)
    run = make_run(tmp_path / "run")

    def evaluate_with(**request):
        from eva_lab.eval.evaluate import EvalRequest, run_evaluation

        return run_evaluation(run, EvalRequest(mode="refined", episodes_per_task=4, execute=4, max_steps=8, **request))

    return run, evaluate_with


def listed(index_path) -> list[dict]:
    import json

    return json.loads(index_path.read_text())["episodes"]


def test_eval_videos_film_the_first_episodes_without_changing_the_result(stand_in_eval, tmp_path):
    run, evaluate_with = stand_in_eval
    filmed = evaluate_with(videos=2, video_size=24)
    assert filmed.path.parent == run.eval and filmed.videos == run.eval_video_index(filmed.path.name)
    episodes = listed(filmed.videos)
    assert [(e["task"], e["episode"]) for e in episodes] == [("reach-v3", 0), ("reach-v3", 1)]
    assert all(e["matches_result"] for e in episodes)
    stored = {e["episode"]: e for e in filmed.data["episodes"]}
    for e in episodes:
        video = run.eval_video(filmed.path.name, e["task"], e["episode"])
        assert run.inside(video) and video.is_file()
        assert (e["success"], e["steps"]) == (stored[e["episode"]]["success"], stored[e["episode"]]["steps"])
        assert e["success"] == solved(e["seed"], refined=True)
        assert len(read_video(video)) == e["frames"] == filmed_frames(e["steps"], 2)
        assert (e["width"], e["height"]) == (4 * 24, read_video(video)[0].shape[0])
    before = filmed.path.read_bytes()
    again = evaluate_with(videos=2)
    assert again.reused and again.path == filmed.path and again.path.read_bytes() == before


def test_eval_videos_asked_of_an_up_to_date_result_play_its_episodes_again(stand_in_eval):
    run, evaluate_with = stand_in_eval
    plain = evaluate_with()
    before = plain.path.read_bytes()
    filmed = evaluate_with(videos=3)
    assert filmed.reused and filmed.path == plain.path and plain.path.read_bytes() == before
    episodes = listed(filmed.videos)
    assert [e["episode"] for e in episodes] == [0, 1, 2] and all(e["matches_result"] for e in episodes)


def test_eval_refuses_more_videos_than_episodes():
    from eva_lab.eval.evaluate import EvalRequest

    with pytest.raises(ValueError, match="videos"):
        EvalRequest(episodes_per_task=2, videos=3)
    with pytest.raises(ValueError, match="video_size"):
        EvalRequest(videos=1, video_size=4)


def test_a_stand_in_decision_films_without_features_or_imagination():
    decision = SimpleNamespace(actions=np.zeros((8, 4)), timings_ms={})
    event = SimpleNamespace(
        index=0,
        t=0,
        decision=decision,
        observation=SimpleNamespace(images={v: np.zeros((8, 8, 3), np.uint8) for v in VIEWS}),
        frames=[
            SimpleNamespace(
                observation=SimpleNamespace(images={v: np.ones((8, 8, 3), np.uint8) for v in VIEWS}), success=True
            )
        ],
    )
    frames = film(tape_of_events("reach-v3", VIEWS, 8, [event]), size=16)
    assert len(frames) == 2 and frames[1][:16, :16].max() == 1


# -- the report's Watch section -------------------------------------------------------------------
def test_the_report_watches_failures_first_with_links_that_resolve_inside_the_run(stand_in_eval):
    import html
    import re

    from reports.build import write_report
    from reports.watch import mime

    run, evaluate_with = stand_in_eval
    filmed = evaluate_with(videos=3)
    outcomes = [e["success"] for e in listed(filmed.videos)]
    assert outcomes == [solved(1_000_000 + i, refined=True) for i in range(3)] and not all(outcomes)
    written = write_report(run.root)
    markdown, page = written.markdown.read_text(), written.html.read_text()
    watch = markdown[markdown.index("## Watch") :]
    links = re.findall(r"\[!\[[^\]]*\]\(([^)]+\.png)\)\]\(([^)]+\.mp4)\)", watch)
    videos = re.findall(r"<video [^>]*poster='([^']+)'><source src='([^']+)' type='([^']+)'>", page)
    types = {html.unescape(kind) for _, _, kind in videos}
    assert types == {mime(e) for e in listed(filmed.videos)} and all(t.startswith("video/mp4") for t in types)
    if video_module._h264_encoder() is not None:
        assert all(t.startswith('video/mp4; codecs="avc1.') for t in types)
    videos = [(poster, video) for poster, video, _ in videos]
    assert len(links) == len(videos) == 3
    for poster, video in [*links, *videos]:
        for link in (poster, video):
            target = (run.report / link).resolve()
            assert target.is_file() and target.is_relative_to(run.eval.resolve()), link
    shown = [int(re.search(r"_(\d+)\.mp4$", video).group(1)) for _, video in links]
    failed = [i for i, ok in enumerate(outcomes) if not ok]
    assert shown == failed + [i for i, ok in enumerate(outcomes) if ok]  # failures first
    assert [int(re.search(r"_(\d+)\.mp4$", v).group(1)) for _, v in videos] == shown


def test_the_report_refuses_a_video_list_that_points_outside_the_run(stand_in_eval):
    import json

    from reports.build import write_report

    run, evaluate_with = stand_in_eval
    filmed = evaluate_with(videos=1)
    data = json.loads(filmed.videos.read_text())
    data["episodes"][0]["task"] = "../../elsewhere"
    filmed.videos.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="videos.json"):
        write_report(run.root)


def test_a_filmed_episode_renders_each_of_its_steps_once():
    """Filming renders every step, the decision frames included, exactly once (no frame is drawn twice)."""
    renders: list[int] = []
    counting_env = counting(renders)
    settings = RolloutSettings(mode="refined", execute=4, max_steps=8)
    plan = [("reach-v3", i) for i in range(4)]
    filmed = run_episodes(
        plan, settings, SignAgent, counting_env, observer=lambda e: None, render_frames=True, progress=False
    )
    assert renders == [t for e in filmed for t in range(e.steps + 1)]
    assert any(e.steps > settings.execute for e in filmed)  # some episode has steps no decision reads
    renders.clear()
    plain = run_episodes(plan, settings, SignAgent, counting_env, progress=False)
    assert len(renders) <= sum(e.decisions + 1 for e in plain) < sum(e.steps + 1 for e in plain)
