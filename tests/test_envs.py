"""The environment protocol: Meta-World backend, instructions, seeds, and LIBERO when installed."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from eva_lab.envs import (
    DEMO_SEED_OFFSET,
    EVAL_SEED_OFFSET,
    HELDOUT_SEED_OFFSET,
    ONPOLICY_SEED_OFFSET,
    VALIDATION_SEED_OFFSET,
    VIEWS,
    demo_seed,
    eval_seed,
    heldout_seed,
    libero_env,  # noqa: E402
    make_env,
)  # noqa: E402
from eva_lab.envs.instructions import INSTRUCTIONS, instruction  # noqa: E402
from eva_lab.envs.metaworld_env import SUITES, TASKS, MetaWorldEnv, canonical_task, expert, suite_tasks  # noqa: E402


@pytest.fixture
def reach():
    with make_env("reach-v3", resolution=64) as env:
        yield env


def test_same_seed_gives_same_start_and_images(reach):
    first = reach.reset(3)
    policy = expert("reach")
    for _ in range(4):
        reach.step(policy(reach))
    other = reach.reset(8)
    again = reach.reset(3)
    assert np.array_equal(first.state, again.state)
    assert all(np.array_equal(first.images[v], again.images[v]) for v in VIEWS)
    assert not np.array_equal(first.state, other.state)


def test_images_are_upright_uint8_at_the_resolution(reach):
    obs = reach.reset(0)
    assert set(obs.images) == set(VIEWS)
    for image in obs.images.values():
        assert image.shape == (64, 64, 3) and image.dtype == np.uint8
    # The corner camera renders upside down; our agentview is exactly its 180-degree rotation.
    raw = mujoco.Renderer(reach.model, 64, 64)
    raw.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    raw.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    raw.update_scene(reach.data, camera="corner")
    corner = raw.render()
    raw.update_scene(reach.data, camera="gripperPOV")
    wrist = raw.render()
    raw.close()
    assert np.array_equal(obs.images["agentview"], corner[::-1, ::-1])
    assert not np.array_equal(obs.images["agentview"], corner)
    assert np.array_equal(obs.images["eye_in_hand"], wrist)
    # Why it is rotated: the corner camera's image-up axis points down in the world, so after
    # the rotation the world's up direction is image-up.
    cam_up = reach.data.cam_xmat[reach.model.camera("corner").id].reshape(3, 3)[:, 1]
    assert cam_up[2] < 0


def test_segmentation_maps_are_aligned_with_the_images(reach):
    obs = reach.reset(2)
    maps = reach.segment()
    raw = mujoco.Renderer(reach.model, 64, 64)
    raw.enable_segmentation_rendering()
    raw.update_scene(reach.data, camera="corner")
    corner = raw.render()
    raw.update_scene(reach.data, camera="gripperPOV")
    wrist = raw.render()
    raw.close()
    assert set(maps) == set(VIEWS) and all(m.shape == (64, 64, 2) for m in maps.values())
    assert np.array_equal(maps["agentview"], corner[::-1, ::-1])  # rotated exactly like the image
    assert np.array_equal(maps["eye_in_hand"], wrist)
    # The end-effector pad geoms are red in the image wherever the map says they are.
    model = reach.model
    pad = [
        g
        for g in range(model.ngeom)
        if model.geom_rgba[g, 0] > 0.9 and model.geom_rgba[g, 1] < 0.1 and model.geom_rgba[g, 3] > 0
    ]
    seg = maps["agentview"]
    on_red_geoms = (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)) & np.isin(seg[..., 0], pad)
    assert on_red_geoms.sum() > 0
    red = obs.images["agentview"][on_red_geoms].astype(int)
    assert np.median(red[:, 0] - red[:, 2]) > 30
    assert reach.render() and list(reach.segment(["eye_in_hand"], 32)) == ["eye_in_hand"]  # both kinds coexist
    with pytest.raises(ValueError, match="unknown view"):
        reach.segment(["topview"])


def test_render_other_views_and_resolutions(reach):
    reach.reset(1)
    images = reach.render(views=["agentview"], resolution=40)
    assert list(images) == ["agentview"] and images["agentview"].shape == (40, 40, 3)
    with pytest.raises(ValueError, match="unknown view"):
        reach.render(views=["topview"])


def test_expert_solves_reach_and_step_reports_success(reach):
    reach.reset(demo_seed(0))
    policy = expert("reach-v3")
    success = False
    for _ in range(reach.max_steps):
        obs, success, done = reach.step(policy(reach))
        if success or done:
            break
    assert success
    assert obs.ee_pos.shape == (3,)
    assert reach.instruction == INSTRUCTIONS["reach-v3"]
    assert reach.action_dim == 4 and reach.max_steps == 500


def test_episode_ends_at_max_steps():
    with MetaWorldEnv("drawer-close", resolution=32, max_steps=3) as env:
        env.reset(0)
        dones = [env.step(np.zeros(4)).done for _ in range(3)]
        assert dones == [False, False, True]
        with pytest.raises(RuntimeError, match="max_steps"):
            env.step(np.zeros(4))


def test_set_state_restores_a_frame_and_its_future_exactly(reach):
    reach.reset(5)
    policy = expert("reach")
    for _ in range(10):
        obs, _, _ = reach.step(policy(reach))
    actions = [policy(reach) * 0.5 for _ in range(4)]
    future = [reach.step(a).observation.state for a in actions]
    reach.reset(5)
    restored = reach.set_state(obs.state)
    assert np.array_equal(restored.state, obs.state)
    assert all(np.array_equal(restored.images[v], obs.images[v]) for v in VIEWS)
    assert all(np.array_equal(reach.step(a).observation.state, s) for a, s in zip(actions, future))
    reach.reset(6)
    assert all(np.array_equal(reach.set_state(obs.state).images[v], obs.images[v]) for v in VIEWS)
    with pytest.raises(ValueError, match="state must have shape"):
        reach.set_state(obs.state[:-1])


def test_steps_without_observing_follow_the_same_trajectory(reach):
    policy = expert("reach")
    reach.reset(7)
    observed = [reach.step(policy(reach)) for _ in range(6)]
    reach.reset(7)
    blind = [reach.step(policy(reach), observe=False) for _ in range(5)]
    last = reach.step(policy(reach))
    assert all(step.observation is None for step in blind)
    assert [s.success for s in blind] == [s.success for s in observed[:5]]
    assert np.array_equal(last.observation.state, observed[-1].observation.state)
    assert all(np.array_equal(last.observation.images[v], observed[-1].observation.images[v]) for v in VIEWS)


@pytest.mark.parametrize("task", ["reach-v3", "pick-place-v3"])
def test_reset_frame_shows_the_new_goal(task):
    # Meta-World moves the goal site in the model at reset; the first frame must show it there.
    with make_env(task, resolution=64) as env:
        start = env.reset(7)
        env.reset(8)
        restored = env.set_state(start.state)
    assert all(np.array_equal(restored.images[v], start.images[v]) for v in VIEWS)


def test_bad_input_is_rejected(reach):
    with pytest.raises(RuntimeError, match="reset"):
        reach.step(np.zeros(4))
    reach.reset(0)
    with pytest.raises(ValueError, match="action must be"):
        reach.step(np.zeros(3))
    with pytest.raises(ValueError, match="action must be"):
        reach.step(np.array([0, 0, np.nan, 0]))
    with pytest.raises(ValueError, match="seed"):
        reach.reset(-1)
    with pytest.raises(ValueError, match="unknown Meta-World task"):
        make_env("fly-v3")
    with pytest.raises(ValueError, match="resolution"):
        make_env("reach-v3", resolution=0)
    with pytest.raises(ValueError, match=r"action must be a finite float vector of shape \(4,\), got str 'left'"):
        reach.step("left")
    with pytest.raises(ValueError, match=r"got shape \(2, 4\)"):
        reach.step(np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"got non-finite values \[0.0, inf, 0.0, 0.0\]"):
        reach.step([0, np.inf, 0, 0])


@pytest.mark.parametrize("resolution", [0, 2049, 100_000])
def test_resolutions_beyond_what_can_be_rendered_are_refused_before_rendering(reach, resolution):
    message = rf"resolution must be an image side in pixels from 1 to 2048 \(MAX_RESOLUTION.*got {resolution}"
    with pytest.raises(ValueError, match=message):
        MetaWorldEnv("reach-v3", resolution=resolution)
    with pytest.raises(ValueError, match=message):
        reach.render(resolution=resolution)


def test_a_framebuffer_the_gl_driver_refuses_is_a_clear_error(reach, monkeypatch):
    def refuse(*args, **kwargs):
        raise mujoco.FatalError("Offscreen framebuffer is not complete, error 0x8cd6")

    monkeypatch.setattr(mujoco, "Renderer", refuse)
    with pytest.raises(ValueError, match=r"MuJoCo cannot render 48 px images offscreen on this machine \(Offscreen"):
        reach.render(resolution=48)  # a resolution without a renderer yet


def test_task_names_and_suites():
    assert canonical_task("reach") == canonical_task("reach-v3") == "reach-v3"
    assert len(TASKS) == 50
    assert len(suite_tasks("mt10")) == 10 and set(suite_tasks("mt10")) <= set(TASKS)
    assert suite_tasks("mt-easy") == ["reach-v3", "button-press-topdown-v3", "drawer-close-v3", "door-open-v3"]
    assert set(SUITES["mt50"]) == set(TASKS)
    with pytest.raises(ValueError, match="unknown suite"):
        suite_tasks("mt11")


def test_every_task_has_a_unique_one_line_instruction():
    assert set(INSTRUCTIONS) == set(TASKS)
    texts = list(INSTRUCTIONS.values())
    assert all(text.strip() and "\n" not in text for text in texts)
    assert len(set(texts)) == len(texts)
    assert instruction("door-open") == INSTRUCTIONS["door-open-v3"]
    with pytest.raises(ValueError):
        instruction("fly")


def test_demo_heldout_and_eval_seeds_are_disjoint():
    assert demo_seed(0) == DEMO_SEED_OFFSET and eval_seed(0) == EVAL_SEED_OFFSET
    last_demo = demo_seed(ONPOLICY_SEED_OFFSET - DEMO_SEED_OFFSET - 1)  # the on-policy range sits above it
    last_heldout = heldout_seed(EVAL_SEED_OFFSET - HELDOUT_SEED_OFFSET - 1)
    assert last_demo < ONPOLICY_SEED_OFFSET < heldout_seed(0) == HELDOUT_SEED_OFFSET and last_heldout < eval_seed(0)
    with pytest.raises(ValueError, match="on-policy seeds start at ONPOLICY_SEED_OFFSET=400000"):
        demo_seed(ONPOLICY_SEED_OFFSET - DEMO_SEED_OFFSET)
    with pytest.raises(ValueError, match="evaluation seeds start at EVAL_SEED_OFFSET=1000000"):
        heldout_seed(EVAL_SEED_OFFSET - HELDOUT_SEED_OFFSET)
    for bad in (-1, 1.5):
        with pytest.raises(ValueError):
            heldout_seed(bad)
    with pytest.raises(ValueError):
        eval_seed(-1)


def test_validation_seeds_are_disjoint_from_test_and_demonstration_seeds():
    last_test = VALIDATION_SEED_OFFSET - EVAL_SEED_OFFSET - 1
    assert eval_seed(last_test) == VALIDATION_SEED_OFFSET - 1 < eval_seed(0, "validation") == VALIDATION_SEED_OFFSET
    assert eval_seed(7, "validation") == VALIDATION_SEED_OFFSET + 7
    with pytest.raises(ValueError, match="below 1000000 \\(where validation starts\\)"):
        eval_seed(last_test + 1)
    with pytest.raises(ValueError, match="split must be one of \\('test', 'validation'\\), got 'train'"):
        eval_seed(0, "train")


def test_libero_task_names_are_parsed():
    assert libero_env.parse_task("libero:libero_object/3") == ("libero_object", "3")
    with pytest.raises(ValueError, match="libero:<suite>"):
        libero_env.parse_task("libero:libero_object")


needs_libero = pytest.mark.skipif(
    not libero_env.available(), reason="LIBERO is not installed (optional extra: pip install -e '.[libero]')"
)


@needs_libero
@pytest.mark.slow
def test_libero_smoke():
    with make_env("libero:libero_object/0", resolution=64) as env:
        assert env.action_dim == 7 and env.instruction
        obs = env.reset(0)
        for _ in range(5):
            obs, success, done = env.step(np.zeros(7))
        for view in VIEWS:
            assert obs.images[view].shape == (64, 64, 3) and obs.images[view].dtype == np.uint8
        assert isinstance(env.check_success(), bool) and not env.check_success()
        assert not success and not done and obs.ee_pos.shape == (3,)
        assert obs.state.shape == (1 + env.model.nq + env.model.nv,)
        restored = env.set_state(obs.state)
        assert all(np.array_equal(restored.images[v], obs.images[v]) for v in VIEWS)


def test_start_keywords_change_that_reset_only(reach):
    clean = reach.reset(4)
    goal = reach.policy_observation[-3:].copy()
    moved = reach.reset(4, hand_offset=[0.05, 0.0, 0.03])
    assert np.allclose(moved.ee_pos - clean.ee_pos, [0.05, 0.0, 0.03], atol=0.01)
    assert np.array_equal(reach.policy_observation[-3:], goal)  # the same draws of the env's generator
    assert np.array_equal(reach.reset(4).state, clean.state)
    reach.reset(4, spread=3.0)
    wide_goal = reach.policy_observation[-3:].copy()
    assert not np.array_equal(wide_goal[:2], goal[:2]) and wide_goal[2] == goal[2]  # x-y widened, height kept
    assert np.array_equal(reach.reset(4).state, clean.state) and np.array_equal(reach.policy_observation[-3:], goal)


def test_distractors_rest_on_the_table_and_leave_the_task_alone():
    with MetaWorldEnv("reach-v3", resolution=32) as env:
        env.reset(3)
        goal = env.policy_observation[-3:].copy()
        env.add_distractors(1)
        assert env.distractors == 1
        obs = env.reset(3)
        assert np.array_equal(env.policy_observation[-3:], goal)
        position = env.place_distractors(np.random.default_rng(0))
        assert position.shape == (1, 3) and np.allclose(env.data.body("distractor0").xpos, position[0])
        assert not all(np.array_equal(obs.images[v], env.render()[v]) for v in VIEWS)  # now in view
        for _ in range(10):
            env.step(np.zeros(4), observe=False)
        assert abs(env.data.body("distractor0").xpos[2] - position[0, 2]) < 2e-3  # it stays on the table


def test_make_env_builds_a_perturbed_env_on_request():
    from eva_lab.envs.perturb import PerturbedEnv

    with make_env("reach-v3", resolution=32, perturbation="light:2") as env:
        assert isinstance(env, PerturbedEnv) and isinstance(env.inner, MetaWorldEnv)
        assert str(env.perturbation) == "light:2"
        assert env.cameras == {"agentview": "corner", "eye_in_hand": "gripperPOV"}
    with make_env("reach-v3", resolution=32, perturbation=None) as env:
        assert isinstance(env, MetaWorldEnv)
