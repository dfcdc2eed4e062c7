"""Environments behind one protocol: Meta-World (default) and LIBERO (optional extra).

``make_env(task, resolution)`` builds either; :mod:`eva_lab.envs.metaworld_env` holds the
Meta-World suites and scripted experts, :mod:`eva_lab.envs.libero_env` the LIBERO backend and
:mod:`eva_lab.envs.perturb` the robustness perturbations (``make_env(task, perturbation="camera:2")``).
"""

from eva_lab.envs.base import (
    DEMO_SEED_OFFSET,
    EVAL_SEED_OFFSET,
    HELDOUT_SEED_OFFSET,
    ONPOLICY_SEED_OFFSET,
    SPLITS,
    VALIDATION_SEED_OFFSET,
    VIEWS,
    Env,
    Observation,
    Step,
    check_seed,
    demo_seed,
    eval_seed,
    heldout_seed,
    onpolicy_seed,
)
from eva_lab.envs.instructions import INSTRUCTIONS, instruction
from eva_lab.envs.make import make_env
from eva_lab.envs.perturb import Perturbation, PerturbedEnv, describe, language_variants, perturbed

__all__ = [
    "DEMO_SEED_OFFSET",
    "EVAL_SEED_OFFSET",
    "HELDOUT_SEED_OFFSET",
    "INSTRUCTIONS",
    "ONPOLICY_SEED_OFFSET",
    "SPLITS",
    "VALIDATION_SEED_OFFSET",
    "VIEWS",
    "Env",
    "Observation",
    "Perturbation",
    "PerturbedEnv",
    "Step",
    "check_seed",
    "demo_seed",
    "describe",
    "eval_seed",
    "heldout_seed",
    "instruction",
    "language_variants",
    "make_env",
    "onpolicy_seed",
    "perturbed",
]
