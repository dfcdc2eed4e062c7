"""LIBERO through the project's pipeline: ``collect --suite libero-object`` (tasks, starts, ``--perturb``),
the demo's LIBERO scale, and a tiny collect, encode, train and evaluate run (slow tier).

Skipped when the optional extra is missing (``make setup-libero`` installs it; CI does).
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from eva_lab.config import preset
from eva_lab.data import collect as collect_module
from eva_lab.data import collect_request
from eva_lab.envs import libero_env
from eva_lab.envs.make import check_perturbation
from eva_lab.envs.perturb import CATEGORIES

pytestmark = pytest.mark.skipif(
    not libero_env.available(), reason="LIBERO is not installed (optional extra: make setup-libero)"
)

SOUP = "libero:libero_object/pick_up_the_alphabet_soup_and_place_it_in_the_basket"
KETCHUP = "libero:libero_object/pick_up_the_ketchup_and_place_it_in_the_basket"


def test_libero_tasks_are_named_by_id_or_name_within_the_suite():
    names = collect_request.task_names("libero-object", ("0", "libero:libero_object/3"))
    assert names[0] == SOUP and names[1] == libero_env.canonical_task("libero:libero_object/3")
    assert collect_request.task_names("libero-object", ())[0] == SOUP
    assert len(collect_request.task_names("libero-object", ())) == 10
    with pytest.raises(ValueError, match="more than once"):
        collect_request.task_names("libero-object", ("0", SOUP))
    with pytest.raises(ValueError, match="out of range"):
        collect_request.task_names("libero-object", ("10",))
    with pytest.raises(ValueError, match="mix LIBERO and Meta-World"):
        collect_request.task_names("mt10", ("reach-v3", SOUP))
    with pytest.raises(ValueError, match="unknown LIBERO suite 'libero-nowhere'"):
        collect_request.task_names("libero-nowhere", ("0",))


def test_fixed_starts_cap_the_attempts_and_a_perturbation_lifts_the_cap():
    assert collect_request.seed_budget([SOUP], 10, 10, "") == 30
    assert collect_request.seed_budget([SOUP], 40, 5, "") == 10  # init states 40-49, none twice
    with pytest.raises(ValueError, match="init states up to 50, but each task has 50"):
        collect_request.seed_budget([SOUP], 48, 3, "")
    assert collect_request.seed_budget([SOUP], 48, 3, "robot:1") == 9
    assert collect_request.seed_budget(["reach-v3"], 48, 3, "") == 9


def test_perturbations_are_checked_against_the_simulator_and_named_in_the_settings():
    assert collect_request.checked_perturbation("robot", [SOUP]) == "robot:1"
    assert collect_request.checked_perturbation("", [SOUP]) == ""
    assert collect_request.checked_perturbation("layout:2", [SOUP]) == "layout:2"  # LIBERO-PRO's moved objects
    with pytest.raises(ValueError, match="'layout' is not supported for 'libero:libero_goal/0'"):
        collect_request.checked_perturbation("layout:1", ["libero:libero_goal/0"])
    with pytest.raises(ValueError, match="perturb='camera:2' changes the visual input, not the start"):
        collect_request.checked_perturbation("camera:2", [SOUP])
    libero = collect_request.collection_settings([SOUP], 64, 0.0, 5, 10, False, "robot:1")
    assert libero["env"] == "libero" and libero["perturbation"] == "robot:1"
    metaworld = collect_request.collection_settings(["reach-v3"], 128, 0.0, 5, 0, True, "")
    assert metaworld == {  # a Meta-World set's attributes, as before perturbed starts existed
        "env": "metaworld",
        "resolution": 128,
        "action_noise": 0.0,
        "settle_steps": 5,
        "seed": 0,
        "split": "heldout",
        "tasks": "reach-v3",
    }
    with pytest.raises(ValueError, match="--perturb does not apply to --on-policy"):
        collect_module.collect(Path("unused"), on_policy="stage3", perturb="robot:1")


def test_only_libero_object_has_a_scripted_expert():
    from eva_lab.envs.libero_expert import PickPlaceExpert, expert_for

    assert isinstance(expert_for(SOUP), PickPlaceExpert)
    with pytest.raises(ValueError, match="no scripted expert for 'libero:libero_10/0'"):
        expert_for("libero:libero_10/0")


@pytest.mark.parametrize("quick", [False, True])
def test_the_demo_never_collects_where_it_evaluates(quick):
    from eva_lab.demo_libero import libero_config, libero_scale

    scale = libero_scale("libero-object", quick)
    factor = collect_request.MAX_ATTEMPTS_FACTOR
    evaluated = set(range(scale["eval_episodes_per_task"]))
    demos = set(range(scale["seed"], scale["seed"] + factor * scale["episodes_per_task"]))
    heldout = set(range(scale["heldout_seed"], scale["heldout_seed"] + factor * scale["heldout_episodes_per_task"]))
    assert not evaluated & demos and not evaluated & heldout and not demos & heldout
    assert max(heldout) < libero_env.INIT_STATES
    config = libero_config(scale["preset"])
    assert config.action.dim == 7 and config.replace(action=preset(scale["preset"]).action) == preset(scale["preset"])
    with pytest.raises(ValueError, match="unknown demo suite 'mt10'"):
        libero_scale("mt10", quick)


@pytest.mark.slow
def test_an_offset_hand_start_moves_the_hand_and_leaves_the_objects():
    env = libero_env.LiberoEnv(SOUP, resolution=16)
    try:
        start = env.reset(0)
        hand, soup = env.ee_pos, env.data.xpos[env.model.body(env.objects_of_interest[0]).id].copy()
        env.reset(0, hand_offset=(0.04, -0.03, 0.02))
        np.testing.assert_allclose(env.ee_pos - hand, (0.04, -0.03, 0.02), atol=0.01)
        np.testing.assert_allclose(env.data.xpos[env.model.body(env.objects_of_interest[0]).id], soup, atol=1e-3)
        assert np.array_equal(env.reset(0).state, start.state)  # the clean start again
        with pytest.raises(ValueError, match="hand_offset must be 3 finite numbers"):
            env.reset(0, hand_offset=(0.1, np.nan, 0))
    finally:
        env.close()


def test_libero_collect_encode_train_and_evaluate(tmp_path, capsys):
    """The slow tier's LIBERO run: 1 task x 2 episodes, a perturbed episode, encode, a few steps of
    stages 1-3 and one evaluation episode on the benchmark's first init state."""
    from eva_lab.demo_libero import libero_config
    from eva_lab.encoders.cache import encode
    from eva_lab.eval.cli import evaluate
    from eva_lab.run import RunDir
    from eva_lab.train.cli import train

    run = RunDir(tmp_path / "run")
    run.ensure_config(config=libero_config("tiny"))
    flags = {"suite": "libero-object", "tasks": ("0",), "resolution": 64}
    assert collect_module.collect(run.root, episodes_per_task=2, seed=1, **flags) == 0
    summary = json.loads(run.collect_summary.read_text())
    assert summary["per_task"][SOUP]["episodes"] == 2 and summary["settings"]["env"] == "libero"
    assert "init state s % 50" in summary["seeds"]
    perturbed = collect_module.collect(run.root, episodes_per_task=1, held_out=True, perturb="robot:1", **flags)
    assert perturbed == 0 and "expert succeeded in 100% of attempts" in capsys.readouterr().out
    assert json.loads(run.heldout.collect_summary.read_text())["settings"]["perturbation"] == "robot:1"
    encode(run.root)
    for stage in (1, 2, 3):
        train(run.root, stage=stage, train_steps=2, batch_size=4, bf16=False)
    assert evaluate(run.root, checkpoint="stage3", episodes_per_task=1, max_steps=16) == 0
    (result,) = run.eval.glob("stage3_refined_*.json")
    episodes = json.loads(result.read_text())["episodes"]
    assert [(e["task"], e["seed"]) for e in episodes] == [(SOUP, 1_000_000)]


def test_a_libero_episode_video_is_one_file_in_its_evaluation_folder(tmp_path):
    from eva_lab.run import RunDir

    run = RunDir(tmp_path / "run")
    video = run.eval_video("stage3_refined_s3_k8_e2.json", SOUP, 1)
    assert video.parent == run.eval_videos("stage3_refined_s3_k8_e2.json")
    assert video.name == "libero-libero_object-pick_up_the_alphabet_soup_and_place_it_in_the_basket_1.mp4"


@pytest.mark.parametrize("quick", [False, True])
def test_the_libero_demo_collects_from_its_own_starts_with_seven_d_actions(quick, tmp_path, monkeypatch):
    import eva_lab.demo as demo_module
    from eva_lab.demo_libero import libero_scale
    from eva_lab.run import RunDir

    calls: list[tuple[str, list[str]]] = []
    monkeypatch.setattr(demo_module, "run_command", lambda command, args: calls.append((command, list(args))) or 0)
    monkeypatch.setattr(demo_module, "_success_table", lambda run, console: None)
    run = RunDir(tmp_path / "run")
    assert demo_module.demo(run=run.root, quick=quick, workers=1, suite="libero-object") == 0
    scale = libero_scale("libero-object", quick)
    (_, train), (_, heldout) = calls[:2]
    sets = ((train, "seed", "episodes_per_task"), (heldout, "heldout_seed", "heldout_episodes_per_task"))
    for args, seed, episodes in sets:
        assert args[args.index("--suite") + 1] == "libero-object" and args[args.index("--seed") + 1] == str(scale[seed])
        assert args[args.index("--episodes-per-task") + 1] == str(scale[episodes])
        assert args[args.index("--tasks") + 1 :][: len(scale["tasks"])] == list(scale["tasks"])
    evaluated = [args[args.index("--episodes-per-task") + 1] for command, args in calls if command == "eval"]
    assert evaluated == [str(scale["eval_episodes_per_task"])] * 2
    assert run.config().action.dim == 7 and run.config().name == scale["preset"]
    (robustness,) = [args for command, args in calls if command == "probe" and args[0] == "robustness"]
    categories = robustness[robustness.index("--categories") + 1 : robustness.index("--episodes-per-task")]
    assert categories == list(CATEGORIES)  # the LIBERO-PRO ones and the visual ones, every one LIBERO takes
    for task, category in itertools.product(scale["tasks"], categories):
        check_perturbation(f"libero:libero_object/{task}", category)


def test_the_summary_says_which_libero_starts_can_repeat():
    from eva_lab.data.collect_summary import libero_starts

    assert "every seed is a fresh start" in libero_starts("robot:1")
    layout = libero_starts("layout:2")
    assert "fresh start" not in layout and "share a start" in layout and "s % 50" in layout
    assert "as the evaluation does" in libero_starts("")
