"""LIBERO's layout and language perturbations, from what LIBERO-PRO ships (:mod:`eva_lab.envs.libero_pro`).

The fast tests read LIBERO-PRO's files only (no scene is built); the module's LIBERO scene is built
once, as the adapter's tests do, and the scripted expert's episode on a perturbed start is slow.
Skipped when the optional extra is missing (``make setup-libero`` installs it).
"""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import numpy as np
import pytest

from eva_lab.envs import libero_env, libero_pro
from eva_lab.envs.perturb import Perturbation, PerturbedEnv, describe, language_variants
from eva_lab.envs.perturb_start import reset_perturbed

pytestmark = pytest.mark.skipif(
    not libero_env.available(), reason="LIBERO is not installed (optional extra: make setup-libero)"
)

SUITE = "libero_object"
NAMES = (
    "alphabet_soup",
    "bbq_sauce",
    "butter",
    "chocolate_pudding",
    "cream_cheese",
    "ketchup",
    "milk",
    "orange_juice",
    "salad_dressing",
    "tomato_sauce",
)
TASKS = tuple(f"pick_up_the_{name}_and_place_it_in_the_basket" for name in NAMES)
"""LIBERO-Object's ten tasks by name (named, not looked up, so these tests build no benchmark)."""
SOUP = f"libero:{SUITE}/{TASKS[0]}"


def _bddl_language(folder: str, task: str) -> str:
    """The ``(:language ...)`` of a task's BDDL file in ``folder`` of LIBERO's installed files."""
    spec = importlib.util.find_spec("libero")
    root = Path(next(iter(spec.submodule_search_locations)), "libero", "bddl_files")
    text = (root / folder / f"{task}.bddl").read_text(encoding="utf-8")
    return re.search(r"\(:language\s*(.*?)\)", text, flags=re.S).group(1).strip()


def test_language_uses_libero_pros_three_paraphrases_and_never_a_training_instruction():
    training = {_bddl_language(SUITE, task).lower() for task in TASKS}
    for task in TASKS:
        phrasings = language_variants(f"libero:{SUITE}/{task}")
        assert len(phrasings) == 3 and len(set(phrasings)) == 3
        assert not {p.lower() for p in phrasings} & training
        assert phrasings[0] == _bddl_language(f"{SUITE}_lan", task)  # level 1 is LIBERO-PRO's _lan suite's
    assert describe(Perturbation("language", 2)).endswith("LIBERO-PRO's paraphrase 2 of 3 (LIBERO)")


def test_each_layout_level_draws_only_its_own_variants_and_reaches_all_of_them():
    for level, variants in libero_pro.LAYOUT_VARIANTS.items():
        drawn = {libero_pro.layout_variant(level, np.random.default_rng([level, seed])) for seed in range(64)}
        assert drawn == set(variants)
    sizes = [sorted({libero_pro.shift_cm(v) for v in libero_pro.LAYOUT_VARIANTS[lv]}) for lv in (1, 2, 3)]
    assert sizes == [[7.0], [14.0], [21.0]]
    with pytest.raises(ValueError, match="'temp_z0.1'"):
        libero_pro.shift_cm("temp_z0.1")
    with pytest.raises(ValueError, match="no init states of temp_y0.5 for pick_up_the_cream_cheese"):
        libero_pro._variant_states(SUITE, TASKS[4], "temp_y0.5")  # LIBERO-PRO's one empty file


class _Recorder:
    """Stands in for a LIBERO env: keeps the start each reset is given."""

    task = SOUP

    def reset(self, seed: int, start: np.ndarray | None = None) -> None:
        self.seed, self.start = seed, start


def _start(level: int, seed: int) -> np.ndarray:
    """The start a ``layout:level`` episode from ``seed`` restores, drawn as :class:`PerturbedEnv` draws it."""
    recorder = _Recorder()
    rng = np.random.default_rng([6, level, 0, seed])
    reset_perturbed(recorder, "layout", level, seed, rng)
    assert recorder.seed == seed
    return recorder.start


def test_a_layout_start_is_one_of_libero_pros_init_states_and_the_same_draw_gives_the_same_one():
    for level, seed in ((1, 7), (2, 57), (3, 7)):
        start = _start(level, seed)
        assert np.array_equal(start, _start(level, seed))
        variant = libero_pro.layout_variant(level, np.random.default_rng([6, level, 0, seed]))
        assert np.array_equal(start, libero_pro._variant_states(SUITE, TASKS[0], variant)[seed % 50])
    assert not np.array_equal(_start(2, 3), _start(2, 4))


def test_layout_is_refused_for_a_suite_without_moved_objects():
    with pytest.raises(ValueError, match=r"'layout' is not supported for 'libero:libero_goal/0'.*libero_object"):
        libero_pro.check_layout("libero:libero_goal/0")


@pytest.fixture(scope="module")
def soup():
    """LIBERO-Object task 0 at 32 px, built once."""
    env = libero_env.LiberoEnv(SOUP, resolution=32)
    yield env
    env.close()


def _object_xy(env: libero_env.LiberoEnv) -> np.ndarray:
    obj, _ = env.objects_of_interest
    return env.data.xpos[env.model.body(obj).id][:2].copy()


def _deepest_contact(env: libero_env.LiberoEnv) -> float:
    """Metres the deepest contact of the scene interpenetrates (0 without contacts)."""
    return -min([env.data.contact[i].dist for i in range(env.data.ncon)] + [0.0])


@pytest.mark.parametrize("level", [1, 3])
def test_a_layout_reset_moves_the_object_settles_it_and_is_deterministic(soup, level):
    soup.reset(5)
    clean = _object_xy(soup)
    wrapped = PerturbedEnv(soup, Perturbation("layout", level))
    wrapped.reset(5)
    moved, state = _object_xy(soup), wrapped.get_state()
    variant = libero_pro.layout_variant(level, np.random.default_rng([6, level, 0, 5]))
    shift = libero_pro.shift_cm(variant) / 100
    assert abs(np.linalg.norm(moved - clean) - shift) < 0.06  # the variant's move, give or take the region's 5 cm
    assert _deepest_contact(soup) < 0.002 and not wrapped.check_success()
    assert np.linalg.norm(soup.data.qvel) < 0.5  # settled: nothing flies apart after the restore
    wrapped.reset(6)
    wrapped.reset(5)
    assert np.array_equal(wrapped.get_state(), state)
    assert wrapped.instruction == soup.instruction


def test_a_language_reset_changes_the_instruction_only(soup):
    clean = soup.reset(3).state
    wrapped = PerturbedEnv(soup, Perturbation("language", 3))
    assert np.array_equal(wrapped.reset(3).state, clean)
    assert wrapped.instruction == language_variants(SOUP)[2] != soup.instruction


@pytest.mark.slow
def test_the_expert_places_the_object_from_a_moved_start(soup):
    from eva_lab.envs.libero_expert import PickPlaceExpert

    expert, wrapped = PickPlaceExpert(), PerturbedEnv(soup, Perturbation("layout", 2))
    wrapped.reset(1)
    for _ in range(wrapped.max_steps):
        _, success, done = wrapped.step(expert(wrapped), observe=False)
        if success or done:
            break
    assert success


def test_the_expert_rate_command_refuses_no_starts_before_building_anything(tmp_path):
    from eva_lab.envs.libero_layout_rate import main

    with pytest.raises(ValueError, match="starts"):
        main(tasks=("0",), starts=0, out=tmp_path / "rate.json")
    assert not (tmp_path / "rate.json").exists()


@pytest.mark.parametrize("level", [1, 2, 3])
def test_the_drift_probe_measures_a_libero_task_at_its_levels_paraphrase(level, monkeypatch):
    from types import SimpleNamespace

    import torch

    from eva_lab import agent
    from probes import drift_measure

    monkeypatch.setattr(agent, "text_tokens", lambda text, phrase, max_tokens: torch.full((2, 3), float(len(phrase))))
    plan = SimpleNamespace(
        config=SimpleNamespace(text=SimpleNamespace(max_tokens=8, encoder="fake")),
        episodes=[SimpleNamespace(task=SOUP, instruction="pick up the alphabet soup and place it in the basket")],
        level=level,
        seed=0,
    )
    result = drift_measure.measure_language(plan, None, Perturbation("language", level))
    at_level = [row["variant"] for row in result.text["variants"] if row["at_level"]]
    assert at_level == [language_variants(SOUP)[libero_pro.LANGUAGE_LEVELS[level][0]]] and result.samples == 1
