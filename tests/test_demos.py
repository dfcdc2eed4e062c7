"""Demonstration files: round trip, crash-safe resume, and reading LIBERO's own layout."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

from eva_lab.data.demos import Demo, DemoFile, DemoWriter


def make_demo(seed: int, task: str = "reach-v3", length: int = 4, size: int = 8) -> Demo:
    rng = np.random.default_rng(seed)
    dones = np.zeros(length, dtype=bool)
    dones[-1] = True
    return Demo(
        key="",
        actions=rng.uniform(-1, 1, (length, 4)).astype(np.float32),
        images={v: rng.integers(0, 256, (length, size, size, 3), dtype=np.uint8) for v in ("agentview", "eye_in_hand")},
        ee_pos=rng.normal(size=(length, 3)),
        states=rng.normal(size=(length, 7)),
        dones=dones,
        task=task,
        instruction=f"do {task}",
        seed=seed,
        success=True,
    )


def assert_same(read: Demo, written: Demo) -> None:
    assert read.length == written.length
    assert (read.task, read.instruction, read.seed, read.success) == (
        written.task,
        written.instruction,
        written.seed,
        written.success,
    )
    np.testing.assert_array_equal(read.actions, written.actions)
    np.testing.assert_array_equal(read.ee_pos, written.ee_pos)
    np.testing.assert_array_equal(read.states, written.states)
    np.testing.assert_array_equal(read.dones, written.dones)
    assert set(read.images) == set(written.images)
    for view in written.images:
        np.testing.assert_array_equal(read.images[view], written.images[view])


def test_round_trip_and_numeric_key_order(tmp_path):
    demos = [make_demo(seed) for seed in range(11)]
    with DemoWriter(tmp_path / "demos.h5", attrs={"resolution": 8, "env": "metaworld"}) as writer:
        for demo in demos:
            writer.add(demo)
    assert not (tmp_path / "demos.h5.parts").exists()
    with DemoFile(tmp_path / "demos.h5") as f:
        assert f.keys() == [f"demo_{i}" for i in range(11)]
        assert len(f) == 11
        assert f.attrs["images_upright"] is True and f.attrs["resolution"] == 8 and f.attrs["total"] == 44
        by_seed = {demo.seed: demo for demo in f}
        for demo in demos:
            assert_same(by_seed[demo.seed], demo)
        key = f.keys()[3]
        seed = f.read(key, images=False).seed
        assert f.read(key, images=False).images == {}
        assert list(f.read(key, views=["eye_in_hand"]).images) == ["eye_in_hand"]
        np.testing.assert_array_equal(f.read_images(key, "agentview", 2), demos[seed].images["agentview"][2])
        np.testing.assert_array_equal(f.read_images(key, "agentview", -1), demos[seed].images["agentview"][-1])
        np.testing.assert_array_equal(
            f.read_images(key, "eye_in_hand", slice(1, 3)), demos[seed].images["eye_in_hand"][1:3]
        )
        with pytest.raises(ValueError, match="no demo"):
            f.read("demo_99")
        with pytest.raises(ValueError, match="no view"):
            f.read_images(key, "topview", 0)
        with pytest.raises(ValueError, match="out of range"):
            f.read_images(key, "agentview", 4)


def test_writer_rejects_bad_and_duplicate_episodes(tmp_path):
    writer = DemoWriter(tmp_path / "demos.h5", attrs={"resolution": 8})
    writer.add(make_demo(0))
    with pytest.raises(ValueError, match="already recorded"):
        writer.add(make_demo(0))
    writer.record_failure("reach-v3", 1, 500)
    with pytest.raises(ValueError, match="already recorded"):
        writer.add(make_demo(1))
    bad = make_demo(2)
    bad.images["agentview"] = bad.images["agentview"][:-1]
    with pytest.raises(ValueError, match="images"):
        writer.add(bad)
    unseeded = make_demo(3)
    unseeded.seed = None
    with pytest.raises(ValueError, match="seed"):
        writer.add(unseeded)
    writer.close()
    with pytest.raises(ValueError, match="resolution"):
        DemoWriter(tmp_path / "demos.h5", attrs={"resolution": 16})
    resumed = DemoWriter(tmp_path / "demos.h5", attrs={"resolution": 8})
    assert resumed.done == {("reach-v3", 0)} and resumed.failed == {("reach-v3", 1)}
    with pytest.raises(FileNotFoundError):
        DemoFile(tmp_path / "missing.h5")


CRASH_SCRIPT = textwrap.dedent(
    """
    import os, sys
    import h5py
    sys.path.insert(0, {tests!r})
    from test_demos import make_demo
    from eva_lab.data import demos as module

    path, point = sys.argv[1], sys.argv[2]
    writer = module.DemoWriter(path, attrs={{"resolution": 8}})
    for seed in map(int, sys.argv[3:]):
        writer.add(make_demo(seed))
    if point == "mid-episode":
        real = h5py.Group.create_dataset
        def dying(self, name, *args, **kwargs):
            if name.endswith("_rgb"):
                os._exit(3)  # killed while the episode's images are half written
            return real(self, name, *args, **kwargs)
        h5py.Group.create_dataset = dying
        writer.add(make_demo(99))
    elif point == "mid-merge":
        def dying_copy(self, *args, **kwargs):
            os._exit(3)  # killed while demos.h5's replacement is being assembled
        h5py.Group.copy = dying_copy
        writer.close()
    elif point == "after-replace":
        def dying_unlink(self, *args, **kwargs):
            os._exit(3)  # killed after the merged file was swapped in, before parts were deleted
        module.Path.unlink = dying_unlink
        writer.close()
    else:
        writer.close()
    """
)


def run_writer(tmp_path: Path, path: Path, point: str, *seeds: int) -> int:
    script = tmp_path / "crash.py"
    script.write_text(CRASH_SCRIPT.format(tests=str(Path(__file__).parent)))
    return subprocess.run([sys.executable, str(script), str(path), point, *map(str, seeds)], check=False).returncode


def test_crash_mid_episode_keeps_finished_episodes_and_resumes(tmp_path):
    path = tmp_path / "demos.h5"
    assert run_writer(tmp_path, path, "mid-episode", 0, 1) == 3
    assert list((tmp_path / "demos.h5.parts").glob("*.tmp")), "the crash should leave a half-written temp file"
    writer = DemoWriter(path, attrs={"resolution": 8})
    assert writer.done == {("reach-v3", 0), ("reach-v3", 1)}
    assert not list((tmp_path / "demos.h5.parts").glob("*.tmp"))
    writer.add(make_demo(99))
    writer.close()
    with DemoFile(path) as f:
        assert sorted(d.seed for d in f) == [0, 1, 99]
        for demo in f:
            assert_same(demo, make_demo(demo.seed))


@pytest.mark.parametrize("point", ["mid-merge", "after-replace"])
def test_crash_while_merging_never_corrupts_or_duplicates(tmp_path, point):
    path = tmp_path / "demos.h5"
    assert run_writer(tmp_path, path, "close", 0) == 0
    before = path.read_bytes()
    assert run_writer(tmp_path, path, point, 1, 2) == 3
    if point == "mid-merge":
        assert path.read_bytes() == before, "demos.h5 must stay the last complete version"
        assert list(tmp_path.glob(".demos.h5.*.tmp")), "the crash should leave the merge's temporary file"
    writer = DemoWriter(path, attrs={"resolution": 8})
    assert not list(tmp_path.glob(".demos.h5.*.tmp")), "reopening the writer removes the stale merge temporary"
    assert writer.done == {("reach-v3", 0), ("reach-v3", 1), ("reach-v3", 2)}
    writer.close()
    with DemoFile(path) as f:
        assert sorted(d.seed for d in f) == [0, 1, 2]
        for demo in f:
            assert_same(demo, make_demo(demo.seed))
    assert not (tmp_path / "demos.h5.parts").exists()


def write_libero_file(path: Path, upright: dict[str, np.ndarray], length: int) -> None:
    """A file in exactly the layout LIBERO's own datasets use (robosuite's bottom-up images)."""
    rng = np.random.default_rng(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["env_name"] = "Libero_Kitchen_Tabletop_Manipulation"
        data.attrs["env_args"] = json.dumps(
            {"type": 1, "env_name": "Libero_Kitchen_Tabletop_Manipulation", "env_kwargs": {}}
        )
        data.attrs["bddl_file_name"] = (
            "chiliocosm/bddl_files/libero_10/KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it.bddl"
        )
        data.attrs["problem_info"] = json.dumps(
            {
                "problem_name": "libero_kitchen_tabletop_manipulation",
                "domain_name": "robosuite",
                "language_instruction": "turn on the stove and put the moka pot on it",
            }
        )
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["tag"] = "libero-v1"
        data.attrs["num_demos"] = 3
        data.attrs["total"] = 3 * length
        for key in ("demo_0", "demo_1", "demo_10"):
            demo = data.create_group(key)
            states = rng.normal(size=(length, 45))
            demo.create_dataset("actions", data=rng.uniform(-1, 1, (length, 7)))
            demo.create_dataset("states", data=states)
            demo.create_dataset("robot_states", data=rng.normal(size=(length, 9)))
            demo.create_dataset("rewards", data=np.eye(1, length, length - 1, dtype=np.uint8)[0])
            demo.create_dataset("dones", data=np.eye(1, length, length - 1, dtype=np.uint8)[0])
            obs = demo.create_group("obs")
            for view, frames in upright.items():
                obs.create_dataset(f"{view}_rgb", data=frames[:, ::-1])  # stored bottom-up
            for name, width in (
                ("ee_pos", 3),
                ("ee_ori", 3),
                ("ee_states", 6),
                ("gripper_states", 2),
                ("joint_states", 7),
            ):
                obs.create_dataset(name, data=rng.normal(size=(length, width)))
            demo.attrs["init_state"] = states[0]
            demo.attrs["model_file"] = "<mujoco model='base'/>"
            demo.attrs["num_samples"] = length


def test_reads_a_libero_file_upright(tmp_path):
    length, size = 5, 16
    upright = {}
    for view in ("agentview", "eye_in_hand"):
        frames = np.zeros((length, size, size, 3), dtype=np.uint8)
        frames[:, : size // 2, :, 0] = 255  # red sky on top
        frames[:, size // 2 :, :, 2] = 255  # blue table below
        frames[:, :, : size // 4, 1] = 200  # green strip on the left (a vertical flip keeps it there)
        upright[view] = frames
    path = tmp_path / "libero.hdf5"
    write_libero_file(path, upright, length)
    with DemoFile(path) as f:
        assert not f.upright
        assert f.keys() == ["demo_0", "demo_1", "demo_10"]
        demo = f.read("demo_10")
        assert demo.instruction == "turn on the stove and put the moka pot on it"
        assert demo.task == "libero:libero_10/KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it"
        assert demo.seed is None and demo.success and demo.length == length
        assert demo.actions.dtype == np.float32 and demo.actions.shape == (length, 7)
        assert demo.states.shape == (length, 45) and demo.ee_pos.shape == (length, 3)
        assert demo.dones.dtype == bool and demo.dones.tolist() == [False] * (length - 1) + [True]
        for view in ("agentview", "eye_in_hand"):
            np.testing.assert_array_equal(demo.images[view], upright[view])
            np.testing.assert_array_equal(f.read_images("demo_1", view, slice(0, 2)), upright[view][:2])
            np.testing.assert_array_equal(f.read_images("demo_1", view, 3), upright[view][3])


def write_some(path: Path, *seeds: int) -> None:
    with DemoWriter(path, attrs={"resolution": 8}) as writer:
        for seed in seeds:
            writer.add(make_demo(seed))


@pytest.mark.parametrize(
    ("damage", "problem"),
    [("truncated", "truncated"), ("random bytes", "corrupt or not HDF5"), ("empty", "corrupt or not HDF5")],
)
def test_a_damaged_file_names_itself_what_is_wrong_and_the_step_that_rebuilds_it(tmp_path, damage, problem):
    path = tmp_path / "runs" / "x" / "demos.h5"
    write_some(path, 0, 1)
    data = path.read_bytes()
    path.write_bytes(
        {"truncated": data[: len(data) // 2], "random bytes": np.random.bytes(len(data)), "empty": b""}[damage]
    )
    rerun = f"delete it and rerun `eva-lab collect --run {path.parent}`"
    expected = rf"{path} is not a readable HDF5 file \({problem}: .*\); .* -- {rerun}"
    with pytest.raises(ValueError, match=expected):
        DemoFile(path)
    with pytest.raises(ValueError, match=expected):
        DemoWriter(path, attrs={"resolution": 8})


def test_a_damaged_demo_inside_a_readable_file_is_named(tmp_path):
    path = tmp_path / "demos.h5"
    write_some(path, 0)
    with h5py.File(path, "a") as f:
        del f["data/demo_0/actions"]
    with DemoFile(path) as demos, pytest.raises(ValueError, match=rf"{path} is damaged: demo 'demo_0' cannot be read"):
        demos.read("demo_0")


def test_a_failed_write_merges_nothing_and_the_next_writer_resumes(tmp_path):
    path = tmp_path / "demos.h5"
    with pytest.raises(RuntimeError, match="stopped"), DemoWriter(path, attrs={"resolution": 8}) as writer:
        writer.add(make_demo(0))
        writer.record_failure("reach-v3", 1, 4)
        raise RuntimeError("stopped")
    assert not path.exists(), "a step that failed must not publish demos.h5"
    with pytest.raises(ValueError, match="unmerged episodes collected with resolution=8, not 16"):
        DemoWriter(path, attrs={"resolution": 16})
    with DemoWriter(path, attrs={"resolution": 8}) as writer:
        assert writer.done == {("reach-v3", 0)} and writer.failed == {("reach-v3", 1)}
        writer.add(make_demo(2))
    with DemoFile(path) as f:
        assert [d.seed for d in f] == [0, 2] and json.loads(f.attrs["failed_episodes"]) == [["reach-v3", 1, 4]]
    assert not path.with_name("demos.h5.parts").exists()


def test_unreadable_parts_are_redone_or_named(tmp_path):
    path = tmp_path / "demos.h5"
    parts = path.with_name("demos.h5.parts")
    with pytest.raises(KeyboardInterrupt), DemoWriter(path, attrs={"resolution": 8}) as writer:
        writer.add(make_demo(0))
        writer.record_failure("reach-v3", 1, 4)
        raise KeyboardInterrupt
    (marker,) = parts.glob("*.failed.json")
    marker.write_text("{garbage")
    with pytest.warns(UserWarning, match="unreadable failure record .* it will be redone"):
        writer = DemoWriter(path, attrs={"resolution": 8})
    assert writer.failed == set() and writer.done == {("reach-v3", 0)}

    # A part whose header reads but whose data does not: named, with the step that collects it again.
    with h5py.File(parts / "broken.h5", "w") as f:
        f.attrs.update(task="reach-v3", seed=5)
        f["actions"] = h5py.ExternalLink("missing.h5", "/actions")
    writer = DemoWriter(path, attrs={"resolution": 8})
    with pytest.raises(ValueError, match=rf"{parts / 'broken.h5'} is damaged: a collected episode not yet merged"):
        writer.close()
    assert not path.exists()
