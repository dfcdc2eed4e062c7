"""The perturbation suite: every category does what it says, deterministically.

Visual perturbations change pixels and nothing else (states, success, the clean render); the same
perturbation and start seed give the same image bit for bit; physical ones change only the start
and keep Meta-World's success test; language variants are never a training instruction.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from eva_lab.envs import VIEWS, make_env  # noqa: E402
from eva_lab.envs.instructions import INSTRUCTIONS  # noqa: E402
from eva_lab.envs.libero_env import LiberoEnv  # noqa: E402
from eva_lab.envs.metaworld_env import DISTRACTOR_CLEARANCE, TASKS, MetaWorldEnv, expert  # noqa: E402
from eva_lab.envs.perturb import (  # noqa: E402
    CATEGORIES,
    LANGUAGE_LEVELS,
    LEVELS,
    MAGNITUDES,
    VISUAL,
    Perturbation,
    PerturbedEnv,
    check_supported,
    describe,
    language_variants,
    perturbed,
)

SEED = 1_000_003
RES = 48


def _images_equal(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> bool:
    return set(a) == set(b) and all(np.array_equal(a[v], b[v]) for v in a)


def _mean_change(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float:
    return float(np.mean([np.abs(a[v].astype(int) - b[v].astype(int)).mean() for v in a]))


def test_the_spec_round_trips_through_its_text():
    spec = Perturbation.parse("camera:2@7")
    assert (spec.category, spec.level, spec.seed, spec.kind) == ("camera", 2, 7, "visual")
    assert Perturbation.parse(str(spec)) == spec and str(Perturbation.parse("noise")) == "noise:1"
    assert [Perturbation(c).kind for c in CATEGORIES] == [
        "visual",
        "physical",
        "language",
        "visual",
        "visual",
        "visual",
        "physical",
    ]


def test_every_perturbation_is_described_in_one_line():
    specs = [Perturbation(c, level) for c in CATEGORIES for level in LEVELS]
    lines = [describe(spec) for spec in specs]
    assert all(line.startswith(f"{spec}: ") and "\n" not in line for spec, line in zip(specs, lines))
    assert len(set(lines)) == len(lines)


def test_language_variants_are_held_out_for_all_50_tasks():
    training = set(INSTRUCTIONS.values())
    for task in TASKS:
        variants = language_variants(task)
        assert len(variants) >= 5 and len(set(variants)) == len(variants), task
        assert not training & set(variants), f"{task}: a variant is a training instruction"
        assert all(v.strip() == v and v and "\n" not in v for v in variants)
    assert language_variants("reach") == language_variants("reach-v3")


@pytest.mark.parametrize("level", LEVELS)
def test_the_language_perturbation_picks_a_variant_deterministically(level):
    spec = Perturbation("language", level)
    allowed = {language_variants("reach-v3")[i] for i in LANGUAGE_LEVELS[level]}
    with make_env("reach-v3", resolution=RES, perturbation=spec) as env, make_env("reach-v3", resolution=RES) as clean:
        picks = []
        for seed in range(SEED, SEED + 6):
            obs, ref = env.reset(seed), clean.reset(seed)
            assert env.instruction in allowed and env.instruction != clean.instruction
            assert np.array_equal(obs.state, ref.state) and _images_equal(obs.images, ref.images)
            picks.append(env.instruction)
        env.reset(SEED + 2)
        assert env.instruction == picks[2]


def _actions(task: str, seed: int, steps: int) -> list[np.ndarray]:
    """The expert's first ``steps`` actions from start ``seed``."""
    actions = []
    with make_env(task, resolution=16) as env:
        env.reset(seed)
        policy = expert(task)
        for _ in range(steps):
            actions.append(policy(env))
            env.step(actions[-1], observe=False)
    return actions


@pytest.mark.parametrize("spec", [f"{c}:{level}" for c in VISUAL for level in (1, 3)])
def test_a_visual_perturbation_changes_pixels_only(spec):
    actions = _actions("reach-v3", SEED, 50)  # the expert reaches the goal at step 47
    with make_env("reach-v3", resolution=RES) as clean, make_env("reach-v3", RES, perturbation=spec) as env:
        ref, got = clean.reset(SEED), env.reset(SEED)
        successes = []
        for action in [None, *actions]:
            if action is not None:
                (ref, ref_success, _), (got, got_success, _) = clean.step(action), env.step(action)
                assert ref_success == got_success
                successes.append(got_success)
            assert np.array_equal(ref.state, got.state) and np.array_equal(ref.ee_pos, got.ee_pos)
            assert not _images_equal(ref.images, got.images)
        assert any(successes) and not successes[0]
        assert _images_equal(env.inner.render(), clean.render())  # the clean render of the same state
        assert np.array_equal(env.get_state(), clean.get_state()) and env.instruction == clean.instruction
        maps = env.segment()
        assert all(maps[v].shape == (RES, RES, 2) for v in VIEWS)


@pytest.mark.parametrize("category", VISUAL)
def test_the_same_seed_gives_the_same_perturbed_image(category):
    spec = Perturbation(category, 2)
    with make_env("reach-v3", RES, perturbation=spec) as one, make_env("reach-v3", RES, perturbation=spec) as two:
        first = one.reset(SEED)
        one.reset(SEED + 1)
        assert _images_equal(two.reset(SEED).images, first.images)
        assert _images_equal(one.reset(SEED).images, first.images) and _images_equal(one.render(), first.images)
        other_start = one.reset(SEED + 1).images
        one.set_state(first.state)
        assert not _images_equal(one.render(), first.images)  # another start draws other parameters
        with make_env("reach-v3", RES) as clean:
            assert _images_equal(one.inner.render(), clean.reset(SEED).images)
        with make_env("reach-v3", RES, perturbation=Perturbation(category, 2, seed=1)) as other_seed:
            assert not _images_equal(other_seed.reset(SEED).images, first.images)
        assert not _images_equal(other_start, first.images)


@pytest.mark.parametrize("category", ["camera", "noise", "background"])
def test_a_higher_level_changes_the_image_more(category):
    change = {}
    with make_env("reach-v3", RES) as clean:
        for level in (1, 3):
            with make_env("reach-v3", RES, perturbation=Perturbation(category, level)) as env:
                seeds = range(SEED, SEED + 3)
                change[level] = np.mean([_mean_change(clean.reset(s).images, env.reset(s).images) for s in seeds])
    assert change[3] > change[1] > 0


def test_the_robot_perturbation_moves_the_hand_start_only():
    largest = MAGNITUDES["robot"]["hand_cm"][-1] / 100
    with make_env("reach-v3", RES) as clean, make_env("reach-v3", RES, perturbation="robot:3") as env:
        for seed in (SEED, SEED + 1):
            ref, got = clean.reset(seed), env.reset(seed)
            moved = np.linalg.norm(got.ee_pos - ref.ee_pos)
            assert 0.3 * largest < moved < 1.2 * largest
            # Objects and goal come from the env's own generator, untouched by the perturbation's draws.
            assert np.array_equal(env.policy_observation[4:7], clean.policy_observation[4:7])
            assert np.array_equal(env.policy_observation[-3:], clean.policy_observation[-3:])
            assert not _images_equal(ref.images, got.images)
        # The unperturbed stream of the wrapped env is unchanged.
        assert np.array_equal(env.inner.reset(SEED).state, clean.reset(SEED).state)
        again = env.reset(SEED + 1).ee_pos
        assert np.array_equal(env.reset(SEED + 1).ee_pos, again)


def test_the_layout_perturbation_widens_starts_and_places_distractors():
    spec = Perturbation("layout", 3)
    with make_env("pick-place-v3", 16) as clean, make_env("pick-place-v3", 16, perturbation=spec) as env:
        space = clean._env._random_reset_space
        low, high = space.low[:2], space.high[:2]
        outside = 0
        for seed in range(SEED, SEED + 12):
            clean.reset(seed)
            env.reset(seed)
            puck = env.policy_observation[4:7]
            outside += bool(np.any(puck[:2] < low - 1e-9) or np.any(puck[:2] > high + 1e-9))
            half = (high - low) / 2 * MAGNITUDES["layout"]["spread"][-1]
            assert np.all(np.abs(puck[:2] - (low + high) / 2) <= half + 1e-9)
            model, data = env.model, env.data
            for i in range(env.distractors):
                block = data.body(f"distractor{i}").xpos
                geom = model.geom(f"distractor{i}").id
                assert abs(block[2] - 0.02) < 2e-3 and np.linalg.norm(block[:2] - puck[:2]) >= DISTRACTOR_CLEARANCE
                assert not np.any((data.contact.geom1 == geom) | (data.contact.geom2 == geom))
        assert outside >= 3 and env.distractors == MAGNITUDES["layout"]["distractors"][-1]
        first = env.reset(SEED).state
        env.reset(SEED + 1)
        assert np.array_equal(env.reset(SEED).state, first)  # the same start, distractors included
        assert env.get_state().shape[0] > clean.get_state().shape[0]  # the blocks' free joints


@pytest.mark.parametrize("spec", ["robot:3", "layout:3"])
def test_a_physical_perturbation_keeps_the_success_check(spec):
    with make_env("reach-v3", 16, perturbation=spec) as env:
        env.reset(SEED)
        policy = expert("reach-v3")
        success = False
        for _ in range(env.max_steps):
            _, success, done = env.step(policy(env), observe=False)
            if success or done:
                break
        assert success
        goal, hand = env.inner._env._target_pos, env.inner._env.tcp_center
        assert np.linalg.norm(goal - hand) <= 0.05  # Meta-World's reach success, measured here


def test_perturbation_draws_leave_the_env_generator_alone():
    with make_env("reach-v3", 16) as env, make_env("reach-v3", 16) as ref:
        wrapped = PerturbedEnv(env, Perturbation("camera", 3))
        wrapped.reset(SEED)
        wrapped.render()
        ref.reset(SEED)
        assert np.array_equal(env._env.np_random.random(4), ref._env.np_random.random(4))


def test_make_env_and_perturbed_build_what_they_say():
    with make_env("reach-v3", 16, perturbation="") as env:
        assert isinstance(env, MetaWorldEnv) and perturbed(env, None) is env
        wrapped = perturbed(env, Perturbation("noise", 2))
        assert isinstance(wrapped, PerturbedEnv) and wrapped.inner is env and str(wrapped.perturbation) == "noise:2"
        assert wrapped.task == env.task and wrapped.model is env.model and wrapped.max_steps == env.max_steps
    with make_env("reach", 16, perturbation=Perturbation("light", 1, seed=3)) as env:
        assert isinstance(env, PerturbedEnv) and env.perturbation.seed == 3 and env.cameras == env.inner.cameras


def test_libero_takes_every_category_where_libero_pro_ships_its_data():
    task = "libero:libero_object/0"
    for category in CATEGORIES:
        if category != "language":  # the language check reads LIBERO-PRO's file (tests/test_perturb_libero.py)
            check_supported(LiberoEnv, task, Perturbation(category))
    with pytest.raises(ValueError, match=r"'layout' is not supported for 'libero:libero_goal/0'.*libero_object"):
        check_supported(LiberoEnv, "libero:libero_goal/0", Perturbation("layout"))


def test_a_perturbed_env_is_not_wrapped_again():
    with make_env("reach-v3", 16, perturbation="camera:1") as env:
        with pytest.raises(ValueError, match="one clean eva_lab Env, got PerturbedEnv"):
            PerturbedEnv(env, Perturbation("light"))


def test_distractors_are_appended_after_the_task_joints():
    with MetaWorldEnv("pick-place-v3", 16) as env:
        before = [env.model.joint(j).name for j in range(env.model.njnt)]
        env.add_distractors(2)
        after = [env.model.joint(j).name for j in range(env.model.njnt)]
        assert after[: len(before)] == before and after[len(before) :] == ["distractor0", "distractor1"]
        assert env.model.jnt_type[-1] == mujoco.mjtJoint.mjJNT_FREE
        with pytest.raises(RuntimeError, match="reset"):
            env.place_distractors(np.random.default_rng(0))
