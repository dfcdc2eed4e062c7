"""Bad inputs of the perturbation suite (:mod:`eva_lab.envs.perturb`).

Each is refused before any environment is built or stepped: the spec (category, level, seed, its
text), what a perturbation applies to (the wrapped object, the task's language, LIBERO's starts),
and the Meta-World start keywords that carry a physical perturbation.
"""

from __future__ import annotations

import pytest

from eva_lab.envs import libero_env, make_env
from eva_lab.envs.perturb import Perturbation, PerturbedEnv, describe, language_variants
from tests.bad_inputs import Case, Paths

UNPHRASED = "libero:libero_90/KITCHEN_SCENE1_open_the_bottom_drawer_of_the_cabinet"
"""A LIBERO task of a suite LIBERO-PRO ships no paraphrases for."""


def _reset(p: Paths, **start: object) -> None:
    with make_env("reach-v3", resolution=16) as env:
        env.reset(0, **start)


def _wrap_twice(p: Paths) -> None:
    with make_env("reach-v3", resolution=16, perturbation="camera:1") as env:
        PerturbedEnv(env, Perturbation("light"))


def _wrap_a_string(p: Paths) -> None:
    with make_env("reach-v3", resolution=16) as env:
        PerturbedEnv(env, "camera:2")


CASES = [
    Case(
        "perturb-unknown-category",
        names=("perturbation category", "'weather'", "camera"),
        call=lambda p: Perturbation.parse("weather"),
    ),
    Case("perturb-level-0", names=("perturbation level", "got 0"), call=lambda p: Perturbation("camera", 0)),
    Case(
        "perturb-colon-without-level",
        names=("CATEGORY[:LEVEL][@SEED]", "'noise:'"),
        call=lambda p: Perturbation.parse("noise:"),
    ),
    Case(
        "perturb-non-ascii-level",
        names=("CATEGORY[:LEVEL][@SEED]", "'noise:²'"),
        call=lambda p: Perturbation.parse("noise:²"),
    ),
    Case(
        "eval-perturb-colon-without-level",
        names=("perturbation must look like CATEGORY[:LEVEL][@SEED]", "'noise:'"),
        argv=lambda p: ["eval", "--run", str(p.run), "--episodes-per-task", "1", "--perturb", "noise:"],
    ),
    Case(
        "perturb-level-4",
        names=("perturbation level", "got 4", "(1, 2, 3)"),
        call=lambda p: Perturbation.parse("noise:4"),
    ),
    Case(
        "perturb-level-not-a-number",
        names=("CATEGORY[:LEVEL]", "'camera:x'"),
        call=lambda p: Perturbation.parse("camera:x"),
    ),
    Case("perturb-level-is-bool", names=("perturbation level", "True"), call=lambda p: Perturbation("light", True)),
    Case(
        "perturb-negative-seed",
        names=("perturbation seed", "got -1"),
        call=lambda p: Perturbation("camera", 1, -1),
    ),
    Case("perturb-seed-not-a-number", names=("'camera:2@x'",), call=lambda p: Perturbation.parse("camera:2@x")),
    Case(
        "perturb-language-unknown-task",
        names=("'fly-v3'", "50 Meta-World v3 tasks"),
        call=lambda p: language_variants("fly-v3"),
    ),
    Case(
        "perturb-language-for-a-libero-suite-without-paraphrases",
        names=(f"'{UNPHRASED}'", "ood_language.yaml", "libero_object"),
        call=lambda p: make_env(UNPHRASED, perturbation="language:2"),
        marks=(pytest.mark.skipif(not libero_env.available(), reason="LIBERO is not installed"),),
    ),
    Case(
        "perturb-layout-for-a-libero-suite-without-moved-objects",
        names=("'layout'", "'libero:libero_goal/0'", "libero_object"),
        call=lambda p: make_env("libero:libero_goal/0", perturbation="layout"),
    ),
    Case(
        "perturb-wraps-a-non-env",
        names=("PerturbedEnv wraps one clean eva_lab Env", "object"),
        call=lambda p: PerturbedEnv(object(), Perturbation("camera")),
    ),
    Case("perturb-wraps-twice", names=("got PerturbedEnv",), call=_wrap_twice),
    Case("perturb-spec-is-a-string", names=("Perturbation.parse", "'camera:2'"), call=_wrap_a_string),
    Case(
        "perturb-make-env-spec-not-text",
        names=("perturbation must be a Perturbation", "3"),
        call=lambda p: make_env("reach-v3", perturbation=3),
    ),
    Case(
        "perturb-describe-a-string",
        names=("describe needs a Perturbation", "'camera'"),
        call=lambda p: describe("camera"),
    ),
    Case("perturb-spread-below-one", names=("spread", ">= 1", "got 0.5"), call=lambda p: _reset(p, spread=0.5)),
    Case(
        "perturb-hand-offset-shape",
        names=("hand_offset must be 3 finite numbers", "[0.1, 0.0]"),
        call=lambda p: _reset(p, hand_offset=[0.1, 0.0]),
    ),
]
