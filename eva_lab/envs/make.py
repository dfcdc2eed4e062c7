"""Building an environment by task name: the backend that runs it and the perturbation around it.

``make_env("reach-v3")`` builds a Meta-World task, ``make_env("libero:libero_object/0")`` a LIBERO
task (optional extra ``pip install -e .[libero]``), ``make_env("reach-v3", perturbation="camera:2")``
the same task under a perturbation (:mod:`eva_lab.envs.perturb`). The backends are imported when a
task needs them, so the protocol (:mod:`eva_lab.envs.base`) loads without either simulator suite.
"""

from __future__ import annotations

from typing import Any

from eva_lab.envs.base import Env
from eva_lab.envs.perturb import as_perturbation, check_supported, perturbed
from eva_lab.validate import non_empty_str


def make_env(task: str, resolution: int = 128, perturbation: Any = None, **kw: Any) -> Env:
    """The environment for ``task``.

    ``"libero:<suite>/<task id or name>"`` (e.g. ``"libero:libero_object/0"``) builds a LIBERO
    task; anything else names one of the 50 Meta-World v3 tasks (``"reach-v3"`` or ``"reach"``).
    ``perturbation`` (a :class:`~eva_lab.envs.perturb.Perturbation`, ``"CATEGORY[:LEVEL]"``, or
    ``None``/``""`` for none) wraps it in a :class:`~eva_lab.envs.perturb.PerturbedEnv`.
    Extra keywords go to the backend (``views``, ``max_steps``, ...).
    """
    non_empty_str("task", task, "a non-empty task name")
    spec = as_perturbation(perturbation)
    if spec is not None:
        check_perturbation(task, spec)
    env = backend_for(task)(task, resolution=resolution, **kw)
    return perturbed(env, spec)


def backend_for(task: str) -> type[Env]:
    """The environment class that runs ``task``: LIBERO for ``libero:<suite>/<task>``, else Meta-World."""
    if task.startswith("libero:"):
        from eva_lab.envs.libero_env import LiberoEnv

        return LiberoEnv
    from eva_lab.envs.metaworld_env import MetaWorldEnv

    return MetaWorldEnv


def check_perturbation(task: str, perturbation: Any) -> None:
    """``ValueError`` unless ``make_env(task, perturbation=...)`` can build ``task`` under it; builds nothing."""
    spec = as_perturbation(perturbation)
    if spec is not None:
        check_supported(backend_for(task), task, spec)
