"""LeRobot v2.x datasets through the demonstration interface, on a synthetic dataset written here."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
Image = pytest.importorskip("PIL.Image")

from eva_lab.config import ActionConfig, EvaConfig, TextConfig, VisionConfig  # noqa: E402
from eva_lab.data.demos import DemoFile  # noqa: E402
from eva_lab.data.episodes import episode_from  # noqa: E402
from eva_lab.data.lerobot import DATA_PATH, LeRobotDemos, import_to_run  # noqa: E402
from eva_lab.data.normalize import ActionNormalizer  # noqa: E402
from eva_lab.data.samplers import make_sampler  # noqa: E402

TASKS = ["open the drawer", "press the button"]
EPISODES = [(0, 5), (1, 3)]  # (task_index, T)
IMAGE_SHAPE = (6, 8, 3)


def action(e: int, t: int) -> list[float]:
    return [100.0 * e + t, -float(t), 0.5]


def image(e: int, t: int, camera: int) -> np.ndarray:
    pixels = np.zeros(IMAGE_SHAPE, dtype=np.uint8)
    pixels[..., 0], pixels[..., 1], pixels[..., 2] = 10 * t + e, camera, np.arange(IMAGE_SHAPE[1])
    return pixels


def png(pixels: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG")
    return buffer.getvalue()


def write_dataset(root: Path, version: str = "v2.1", video_camera: bool = False, done_column: bool = True) -> Path:
    features = {
        "action": {"dtype": "float32", "shape": [3], "names": None},
        "observation.state": {"dtype": "float32", "shape": [2], "names": None},
        "observation.images.top": {
            "dtype": "image",
            "shape": list(IMAGE_SHAPE),
            "names": ["height", "width", "channel"],
        },
        "observation.images.wrist": {
            "dtype": "image",
            "shape": list(IMAGE_SHAPE),
            "names": ["height", "width", "channel"],
        },
        "timestamp": {"dtype": "float32", "shape": [1]},
        "frame_index": {"dtype": "int64", "shape": [1]},
        "episode_index": {"dtype": "int64", "shape": [1]},
        "index": {"dtype": "int64", "shape": [1]},
        "task_index": {"dtype": "int64", "shape": [1]},
    }
    if done_column:
        features["next.done"] = {"dtype": "bool", "shape": [1]}
    if video_camera:
        features["observation.images.side"] = {
            "dtype": "video",
            "shape": list(IMAGE_SHAPE),
            "names": ["height", "width", "channel"],
        }
    info = {
        "codebase_version": version,
        "fps": 10,
        "chunks_size": 1000,
        "data_path": DATA_PATH,
        "total_episodes": len(EPISODES),
        "features": features,
    }
    (root / "meta").mkdir(parents=True)
    (root / "meta" / "info.json").write_text(json.dumps(info))
    (root / "meta" / "tasks.jsonl").write_text(
        "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(TASKS))
    )
    (root / "meta" / "episodes.jsonl").write_text(
        "".join(
            json.dumps({"episode_index": e, "tasks": [TASKS[task]], "length": T}) + "\n"
            for e, (task, T) in enumerate(EPISODES)
        )
    )
    offset = 0
    for e, (task, T) in enumerate(EPISODES):
        order = list(range(T))[::-1] if e == 0 else list(range(T))  # episode 0 is stored out of frame order
        columns = {
            "action": pa.array([action(e, t) for t in order], type=pa.list_(pa.float32())),
            "observation.state": pa.array([[float(t), 0.0] for t in order], type=pa.list_(pa.float32())),
            "observation.images.top": pa.array(
                [{"bytes": png(image(e, t, 0)), "path": None} for t in order],
                type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]),
            ),
            "observation.images.wrist": pa.array([png(image(e, t, 1)) for t in order], type=pa.binary()),
            "timestamp": pa.array([t / 10 for t in order], type=pa.float32()),
            "frame_index": pa.array(order, type=pa.int64()),
            "episode_index": pa.array([e] * T, type=pa.int64()),
            "index": pa.array([offset + t for t in order], type=pa.int64()),
            "task_index": pa.array([task] * T, type=pa.int64()),
        }
        if done_column:
            columns["next.done"] = pa.array([t == T - 1 for t in order])
        path = root / DATA_PATH.format(episode_chunk=0, episode_index=e)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
        offset += T
    return root


def test_episodes_read_as_demos_with_actions_images_and_instruction(tmp_path):
    demos = LeRobotDemos(write_dataset(tmp_path / "ds"))
    assert demos.keys() == ["episode_000000", "episode_000001"]
    assert demos.views("episode_000000") == ["top", "wrist"] and len(demos) == 2
    demo = demos.read("episode_000000")
    assert demo.key == "episode_000000" and demo.length == 5
    assert demo.actions.dtype == np.float32
    np.testing.assert_array_equal(demo.actions, [action(0, t) for t in range(5)])  # sorted by frame_index
    assert set(demo.images) == {"top", "wrist"}
    assert demo.images["top"].dtype == np.uint8 and demo.images["top"].shape == (5, *IMAGE_SHAPE)
    np.testing.assert_array_equal(demo.images["top"], np.stack([image(0, t, 0) for t in range(5)]))
    np.testing.assert_array_equal(demo.images["wrist"], np.stack([image(0, t, 1) for t in range(5)]))
    assert demo.task == demo.instruction == "open the drawer"
    assert demo.dones.tolist() == [False, False, False, False, True]
    assert demo.success is True and demo.seed == 0  # the episode index
    assert demo.states is None and demo.ee_pos is None
    second = demos.read("episode_000001", images=False)
    assert second.images == {} and second.instruction == "press the button" and second.seed == 1
    assert [d.key for d in demos] == demos.keys()
    np.testing.assert_array_equal(second.actions, [action(1, t) for t in range(3)])


def test_selected_views_renamed_views_and_image_slices(tmp_path):
    root = write_dataset(tmp_path / "ds", done_column=False)
    demos = LeRobotDemos(root, view_names={"top": "agentview", "wrist": "eye_in_hand"})
    assert demos.views("episode_000001") == ["agentview", "eye_in_hand"]
    demo = demos.read("episode_000001", views=["eye_in_hand"])
    assert list(demo.images) == ["eye_in_hand"]
    assert demo.dones.tolist() == [False, False, True]  # no next.done column: the last frame ends it
    frames = demos.read_images("episode_000000", "agentview", slice(1, 4))
    np.testing.assert_array_equal(frames, np.stack([image(0, t, 0) for t in (1, 2, 3)]))
    np.testing.assert_array_equal(demos.read_images("episode_000000", "agentview", -1), image(0, 4, 0))
    with pytest.raises(ValueError, match="view 'top' is not a camera"):
        demos.read_images("episode_000000", "top", slice(0, 1))
    with pytest.raises(ValueError, match=r"renames camera\(s\) \['front'\]"):
        LeRobotDemos(root, view_names={"front": "agentview"})
    with pytest.raises(ValueError, match="'demo_0' is not an episode"):
        demos.read("demo_0")


def test_video_cameras_are_a_clear_error_only_when_their_images_are_needed(tmp_path):
    demos = LeRobotDemos(write_dataset(tmp_path / "ds", video_camera=True))
    with pytest.raises(
        ValueError, match="'observation.images.side' .* is stored as video; decoding LeRobot videos is not supported"
    ):
        demos.read("episode_000000")
    assert list(demos.read("episode_000000", views=["top"]).images) == ["top"]
    assert demos.read("episode_000000", images=False).length == 5
    with DemoFile(import_to_run(demos.root, tmp_path / "run", views=["wrist"])) as imported:
        assert list(imported.read("demo_0").images) == ["wrist"]


def test_unsupported_layout_and_missing_pyarrow(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="codebase_version 'v3.0'; expected one of"):
        LeRobotDemos(write_dataset(tmp_path / "v3", version="v3.0"))
    with pytest.raises(ValueError, match="meta/info.json is missing"):
        LeRobotDemos(tmp_path / "nothing")
    demos = LeRobotDemos(write_dataset(tmp_path / "ds"))
    monkeypatch.setitem(sys.modules, "pyarrow.parquet", None)
    with pytest.raises(ImportError, match=r"pip install -e \.\[lerobot\]"):
        demos.read("episode_000000")


def test_lerobot_demos_feed_the_samplers_unchanged(tmp_path):
    demos = LeRobotDemos(write_dataset(tmp_path / "ds"))
    config = EvaConfig(
        name="lerobot-toy",
        vision=VisionConfig(views=("top",), patches_per_view=1, feature_dim=2),
        text=TextConfig(dim=3, max_tokens=4),
        action=ActionConfig(dim=3, horizon=4, kind="absolute"),
    )
    episodes = []
    for key in demos.keys():
        demo = demos.read(key, images=False)
        features = np.zeros((demo.length, 1, 2), dtype=np.float16)
        episodes.append(episode_from(demo, features, np.ones((2, 3), dtype=np.float16), np.array([True, True]), config))
    normalizer = ActionNormalizer.fit([e.actions for e in episodes])
    batch = make_sampler(2, episodes, config, normalizer, seed=0).sample(64)
    raw = normalizer.unnormalize(batch["actions"])
    for i in range(64):
        e, t = int(batch["episode"][i]), int(batch["t"][i])
        T = EPISODES[e][1]
        expected = [action(e, min(t + h, T - 1)) for h in range(4)]  # absolute: the last action is held
        torch.testing.assert_close(raw[i], torch.tensor(expected), atol=1e-4, rtol=0)


def test_import_to_run_writes_demos_h5_that_demofile_reads_back(tmp_path):
    root = write_dataset(tmp_path / "ds")
    path = import_to_run(root, tmp_path / "run", view_names={"top": "agentview", "wrist": "eye_in_hand"})
    assert path == tmp_path / "run" / "demos.h5"
    assert (
        import_to_run(root, tmp_path / "run", view_names={"top": "agentview", "wrist": "eye_in_hand"}) == path
    )  # resumes: nothing new
    with DemoFile(path) as demos:
        assert demos.keys() == ["demo_0", "demo_1"]
        demo = demos.read("demo_0")
        assert demo.instruction == "open the drawer" and demo.seed == 0
        np.testing.assert_array_equal(demo.actions, [action(0, t) for t in range(5)])
        np.testing.assert_array_equal(demo.images["eye_in_hand"], np.stack([image(0, t, 1) for t in range(5)]))
        assert demos.read("demo_1", images=False).length == 3


def test_damaged_metadata_and_episode_files_are_named(tmp_path):
    root = write_dataset(tmp_path / "ds")
    (root / "meta" / "info.json").write_text("{not json")
    with pytest.raises(ValueError, match=r"meta/info.json is not valid JSON"):
        LeRobotDemos(root)

    root = write_dataset(tmp_path / "ds2")
    episodes = root / "meta" / "episodes.jsonl"
    episodes.write_text(episodes.read_text() + "{broken\n")
    with pytest.raises(ValueError, match=r"episodes.jsonl, line 3, is not JSON .*; expected one JSON object per line"):
        LeRobotDemos(root)

    root = write_dataset(tmp_path / "ds3")
    part = root / DATA_PATH.format(episode_chunk=0, episode_index=1)
    part.write_bytes(part.read_bytes()[:50])
    demos = LeRobotDemos(root)
    with pytest.raises(ValueError, match=rf"{part} cannot be read as episode 1 \(.*\); expected a parquet file"):
        demos.read("episode_000001")


def test_the_import_command_writes_the_runs_demos_and_refuses_a_bad_rename(tmp_path, capsys):
    from eva_lab.cli import main

    root, run = write_dataset(tmp_path / "ds"), tmp_path / "run"
    argv = ["import", "--lerobot", str(root), "--run", str(run), "--rename", "top=agentview", "wrist=eye_in_hand"]
    assert main(argv) == 0
    assert capsys.readouterr().out == f"import: 2 LeRobot episode(s) of {root} in {run / 'demos.h5'}\n"
    with DemoFile(run / "demos.h5") as demos:
        assert demos.keys() == ["demo_0", "demo_1"] and set(demos.read("demo_1").images) == {"agentview", "eye_in_hand"}
    assert main([*argv[:5], "--rename", "top"]) == 2
    assert capsys.readouterr().err == "eva-lab import: --rename 'top' must look like CAMERA=VIEW, e.g. top=agentview\n"
