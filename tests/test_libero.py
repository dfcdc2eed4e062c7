"""LIBERO end to end: the adapter, the scripted pick-and-place expert, and files in LIBERO's layout.

Skipped when the optional extra is missing (``make setup-libero`` installs it; CI does).
"""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from eva_lab.data.demos import DemoFile
from eva_lab.data.expert_rollout import rollout
from eva_lab.envs import libero_env
from eva_lab.envs.base import VIEWS

pytestmark = pytest.mark.skipif(
    not libero_env.available(), reason="LIBERO is not installed (optional extra: make setup-libero)"
)

SOUP = "libero:libero_object/0"
OBJECT_TASKS = 10
"""LIBERO-Object's task count."""


@pytest.fixture(scope="module")
def soup():
    """LIBERO-Object task 0 (``pick the alphabet soup and place it in the basket``) at 32 px."""
    env = libero_env.LiberoEnv(SOUP, resolution=32)
    yield env
    env.close()


def scripted_episode(env, seed: int) -> tuple[bool, int]:
    """The expert from start ``seed`` without rendering: (success, steps taken)."""
    from eva_lab.envs.libero_expert import PickPlaceExpert

    expert = PickPlaceExpert()
    env.reset(seed)
    for t in range(env.max_steps):
        _, success, done = env.step(expert(env), observe=False)
        if success or done:
            return success, t + 1
    return False, env.max_steps


def test_adapter_resets_steps_renders_and_a_scripted_grasp_succeeds(soup):
    obs = soup.reset(0)
    assert soup.instruction == "pick the alphabet soup and place it in the basket"
    assert soup.objects_of_interest == ("alphabet_soup_1_main", "basket_1_main")
    for view in VIEWS:
        assert obs.images[view].shape == (32, 32, 3) and obs.images[view].dtype == np.uint8
    assert obs.state.shape == (1 + soup.model.nq + soup.model.nv,) and not soup.check_success()
    width, _ = soup.gripper_opening
    assert width > 0.07  # starts open
    success, steps = scripted_episode(soup, 0)
    assert success and soup.check_success() and steps < soup.max_steps
    after = soup.observe()
    assert not np.array_equal(after.images["agentview"], obs.images["agentview"])
    restored = soup.set_state(after.state)
    assert all(np.array_equal(restored.images[v], after.images[v]) for v in VIEWS)
    assert np.array_equal(soup.reset(0).state, obs.state)  # the same start, whatever the last episode did


@pytest.mark.slow
@pytest.mark.parametrize("task", range(OBJECT_TASKS))
def test_the_expert_places_every_object_in_the_basket(task):
    env = libero_env.LiberoEnv(f"libero:libero_object/{task}", resolution=32)
    try:
        success, _ = scripted_episode(env, 0)
    finally:
        env.close()
    assert success, f"the expert failed task {task} from init state 0"


@pytest.mark.slow
def test_expert_episodes_write_in_libero_layout(soup, tmp_path):
    from eva_lab.data.libero_layout import write_libero_file
    from eva_lab.envs.libero_expert import PickPlaceExpert

    demo = rollout(soup, PickPlaceExpert(), 2)
    assert demo.success
    path = write_libero_file(tmp_path / "pick_up_the_alphabet_soup_demo.hdf5", soup, [demo])
    n, t = soup.model.nq + soup.model.nv + 1, demo.length
    with h5py.File(path, "r") as f:
        data = f["data"]
        assert json.loads(data.attrs["problem_info"])["language_instruction"] == soup.instruction
        assert data.attrs["macros_image_convention"] == "opengl" and data.attrs["bddl_file_name"].endswith(".bddl")
        assert data.attrs["num_demos"] == 1 and data.attrs["total"] == t and "env_args" in data.attrs
        group = data["demo_0"]
        shapes = {key: group[key].shape for key in ("actions", "states", "robot_states", "rewards", "dones")}
        assert shapes == {"actions": (t, 7), "states": (t, n), "robot_states": (t, 9), "rewards": (t,), "dones": (t,)}
        obs = {key: group["obs"][key].shape for key in group["obs"]}
        assert obs == {
            "agentview_rgb": (t, 32, 32, 3),
            "eye_in_hand_rgb": (t, 32, 32, 3),
            "ee_pos": (t, 3),
            "ee_ori": (t, 3),
            "ee_states": (t, 6),
            "gripper_states": (t, 2),
            "joint_states": (t, 7),
        }
        assert group.attrs["num_samples"] == t and np.array_equal(group.attrs["init_state"], demo.states[0])
        assert "<mujoco" in group.attrs["model_file"]
        np.testing.assert_allclose(group["obs/ee_pos"][()], demo.ee_pos, atol=1e-6)
    with DemoFile(path) as f:
        back = f.read("demo_0")
    assert back.task == soup.task and back.success
    for view in VIEWS:
        np.testing.assert_array_equal(back.images[view], demo.images[view])  # flipped back upright
    np.testing.assert_array_equal(back.states, demo.states)
    np.testing.assert_array_equal(back.actions, demo.actions)
