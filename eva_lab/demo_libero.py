"""The demo's LIBERO scale: ``eva-lab demo --suite libero-object`` (paper Sec. 4, LIBERO-Object).

The same pipeline as the Meta-World demo (:mod:`eva_lab.demo`) on LIBERO-Object with the
scripted pick-and-place expert (:mod:`eva_lab.envs.libero_expert`), smaller because a LIBERO
step costs 4.3 times a Meta-World one: three of the suite's ten tasks (ids 0-2), 10
demonstrations each, the ``small`` model, 10 evaluation episodes per task and mode; ``--quick``
runs one task with 2 demonstrations and the ``tiny`` model.

Starts: a LIBERO task has 50 fixed init states and evaluation episode k starts from init state
k, so the demonstrations are collected from init states after the evaluation's (``--seed``,
:data:`TRAIN_SEED`) and the held-out set after every init state the demonstrations may try
(:data:`HELDOUT_SEED`): no collected episode starts where an evaluation episode does. The model's
actions are LIBERO's 7-d OSC deltas (:func:`libero_config`). docs/architecture.md, "Data splits",
says the same for LIBERO's starts.

Robustness: after the other probes the demo runs ``eva-lab probe robustness`` (paper Sec. 4.2, the
robustness table, :mod:`probes.robustness`): Stage 2 against Stage 3, paired start by start, on the
clean tasks and under each of the seven categories at level 1 -- the visual ones, the hand's start,
and LIBERO-PRO's moved objects and paraphrased instructions (:mod:`eva_lab.envs.libero_pro`) -- at
:data:`ROBUSTNESS_EPISODES` start per task and :data:`ROBUSTNESS_MAX_STEPS` steps (its own clean
cells at that scale, so every cell pairs); the report's robustness section shows the table.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from eva_lab.config import EvaConfig, preset
from eva_lab.data.collect_request import MAX_ATTEMPTS_FACTOR
from eva_lab.envs.libero_env import INIT_STATES, SUITES
from eva_lab.envs.perturb import CATEGORIES

ACTION_DIM = 7
"""LIBERO's actions: OSC position and rotation deltas and the gripper."""

EVAL_EPISODES = 10
"""Evaluation episodes per task and mode at the full scale: init states 0-9."""
EPISODES = 10
"""Demonstrations per task at the full scale."""
HELDOUT_EPISODES = 2
"""Held-out episodes per task at the full scale."""
TRAIN_SEED = EVAL_EPISODES
"""The demonstrations' first init state: the one after the evaluation's."""
HELDOUT_SEED = TRAIN_SEED + MAX_ATTEMPTS_FACTOR * EPISODES
"""The held-out set's first init state: after every start the demonstrations' attempts may use."""

EXECUTE = 8
"""K, the actions executed per decision, in the evaluations and the robustness cells."""
ROBUSTNESS_LEVEL = 1
"""The level of every category in the demo's robustness table (mild)."""
ROBUSTNESS_EPISODES = 1
"""Starts per task of each robustness cell: 8 conditions x 2 stages x 3 tasks = 48 episodes at the full scale."""
ROBUSTNESS_MAX_STEPS = 200
"""Time limit of a robustness episode: the scripted expert places an object in 90-141 steps."""


def robustness_probe(max_steps: int) -> tuple[str, ...]:
    """The demo's ``probe robustness`` step: every category at :data:`ROBUSTNESS_LEVEL`."""
    return (
        "robustness",
        "--level",
        str(ROBUSTNESS_LEVEL),
        "--categories",
        *CATEGORIES,
        "--episodes-per-task",
        str(ROBUSTNESS_EPISODES),
        "--execute",
        str(EXECUTE),
        "--max-steps",
        str(max_steps),
    )


FULL: dict[str, Any] = {
    "preset": "small",
    "suite": "libero-object",
    "tasks": ("0", "1", "2"),
    "episodes_per_task": EPISODES,
    "eval_episodes_per_task": EVAL_EPISODES,
    "execute": EXECUTE,
    "stage_steps": (1000, 1500, 1000),
    "heldout_episodes_per_task": HELDOUT_EPISODES,
    "seed": TRAIN_SEED,
    "heldout_seed": HELDOUT_SEED,
    "decoder_steps": 600,
    "decoder_cached": False,
    "probes": (
        ("invariance",),
        ("heatmap",),
        ("fidelity", "--max-frames", "128"),
        robustness_probe(ROBUSTNESS_MAX_STEPS),
    ),
    "eval_videos": 1,
}
"""The ``DemoScale`` fields of ``eva-lab demo --suite libero-object``, estimated (not measured) at 40-60 min
on a 2-core Intel Xeon: the Meta-World demo's training (the same steps; 26 min there for that whole demo)
plus LIBERO's simulation. A LIBERO step costs 4.3 times a Meta-World one (0.156 against 0.036 CPU-s
with both 128 px views, ``collect.json`` on a loaded 2-core AMD EPYC) and building a task about 18 s;
the demo steps 4800 collected and at most 16800 evaluated LIBERO steps, and trains its own decoder
(the cached decoders learn Meta-World's scenes). Its ``--quick`` run took 15 min on that loaded EPYC before
the robustness step; that step adds at most 48 episodes of 200 steps (9600 steps, about 25 CPU-min at
that cost per step; most successful episodes end sooner) and builds a task for each of its 48 evaluations
(about 15 min at 18 s a build)."""

QUICK: dict[str, Any] = {
    **FULL,
    "preset": "tiny",
    "tasks": ("0",),
    "episodes_per_task": 2,
    "eval_episodes_per_task": 2,
    "stage_steps": (40, 40, 20),
    "eval_max_steps": 60,
    "heldout_episodes_per_task": 1,
    "seed": 2,
    "heldout_seed": 2 + MAX_ATTEMPTS_FACTOR * 2,
    "decoder_steps": 30,
    "probes": (("invariance",), robustness_probe(60)),
}
"""Smoke scale of ``--suite libero-object --quick``: one task, 2 demonstrations, 2 short evaluation episodes,
and the robustness table on one 60-step episode per cell (16 episodes)."""


def _check_starts(scale: dict[str, Any]) -> None:
    """The evaluation, demonstration and held-out init states of ``scale`` are disjoint and exist."""
    demos_end = scale["seed"] + MAX_ATTEMPTS_FACTOR * scale["episodes_per_task"]
    heldout_end = scale["heldout_seed"] + MAX_ATTEMPTS_FACTOR * scale["heldout_episodes_per_task"]
    if scale["eval_episodes_per_task"] > scale["seed"] or demos_end > scale["heldout_seed"]:
        raise ValueError(f"the LIBERO demo's starts overlap: {scale}")
    if heldout_end > INIT_STATES:
        raise ValueError(f"the LIBERO demo's held-out set needs init states up to {heldout_end - 1}")


def libero_scale(suite: str, quick: bool) -> dict[str, Any]:
    """The ``DemoScale`` fields of the demo on LIBERO ``suite`` (``libero-object``)."""
    if suite not in SUITES:
        raise ValueError(f"unknown demo suite {suite!r}; expected one of {sorted(SUITES)} (or none for Meta-World)")
    scale = {**(QUICK if quick else FULL), "suite": suite}
    _check_starts(scale)
    return scale


def libero_config(preset_name: str) -> EvaConfig:
    """The named preset with LIBERO's 7-d actions (the run's ``config.json``)."""
    base = preset(preset_name)
    return base.replace(action=dataclasses.replace(base.action, dim=ACTION_DIM))
