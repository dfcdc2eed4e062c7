"""The 50 Meta-World v3 tasks behind the :class:`~eva_lab.envs.base.Env` protocol.

* Tasks by name, with or without the ``-v3`` suffix; named suites in :data:`SUITES`.
* Seeded fresh starts: each ``reset(seed)`` draws the object and goal positions from
  Meta-World's own randomisation, seeded by ``seed`` (the same seed gives the same start and
  the same images).
* Two cameras: the fixed ``corner`` camera (rendered upside down by MuJoCo, rotated by 180
  degrees here) is ``agentview``; the wrist ``gripperPOV`` camera is ``eye_in_hand``.
* Success is Meta-World's ``info["success"]``; actions are 4-d (xyz delta, gripper) in [-1, 1].
* :func:`expert` gives Meta-World's scripted policy for a task.

The flattened state is MuJoCo's ``mjSTATE_INTEGRATION`` vector (time, qpos, qvel, activations,
warm start, controls, applied forces, mocap pose, ...) followed by ``model.body_pos`` and
``model.site_pos``, because Meta-World moves bodies and goal sites in the model at every reset.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from metaworld.env_dict import ALL_V3_ENVIRONMENTS  # noqa: E402
from metaworld.policies import ENV_POLICY_MAP  # noqa: E402
from metaworld.policies.policy import Policy  # noqa: E402

from eva_lab.envs.base import VIEWS, Env, Observation, Renderer, check_seed  # noqa: E402
from eva_lab.envs.instructions import INSTRUCTIONS  # noqa: E402
from eva_lab.validate import positive_int  # noqa: E402

TASKS: tuple[str, ...] = tuple(ALL_V3_ENVIRONMENTS)
"""All 50 Meta-World v3 task names."""

SUITES: dict[str, list[str]] = {
    "mt10": [
        "reach-v3",
        "push-v3",
        "pick-place-v3",
        "door-open-v3",
        "drawer-open-v3",
        "drawer-close-v3",
        "button-press-topdown-v3",
        "peg-insert-side-v3",
        "window-open-v3",
        "window-close-v3",
    ],
    "mt-easy": ["reach-v3", "button-press-topdown-v3", "drawer-close-v3", "door-open-v3"],
    "mt50": list(TASKS),
}
"""Named task lists: Meta-World's MT10, the four-task CPU benchmark of docs/architecture.md, and all 50."""

CAMERAS = {"agentview": "corner", "eye_in_hand": "gripperPOV"}
UPSIDE_DOWN = ("agentview",)
_STATE_SPEC = mujoco.mjtState.mjSTATE_INTEGRATION


def canonical_task(task: str) -> str:
    """``"reach"`` or ``"reach-v3"`` -> ``"reach-v3"``; ValueError for anything else."""
    name = task if isinstance(task, str) and task.endswith("-v3") else f"{task}-v3"
    if name not in ALL_V3_ENVIRONMENTS:
        raise ValueError(f"unknown Meta-World task {task!r}; expected one of the 50 v3 tasks, e.g. {list(TASKS[:3])}")
    return name


def suite_tasks(name: str) -> list[str]:
    """The tasks of a named suite (see :data:`SUITES`)."""
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; expected one of {sorted(SUITES)}")
    return list(SUITES[name])


class MetaWorldEnv(Env):
    """One Meta-World v3 task with goal-observable low-dim state (what its expert reads)."""

    def __init__(
        self,
        task: str,
        resolution: int = 128,
        views: Sequence[str] = VIEWS,
        max_steps: int | None = None,
    ) -> None:
        super().__init__(resolution, views)
        self._task = canonical_task(task)
        env = ALL_V3_ENVIRONMENTS[self._task]()
        # Goal-observable, freshly randomised starts drawn from the env's seeded generator.
        env._partially_observable = False
        env.__dict__.pop("sawyer_observation_space", None)
        env._set_task_called = True
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True
        if max_steps is not None:
            env.max_path_length = positive_int("max_steps", max_steps)
        self._env: Any = env
        self._vector: np.ndarray | None = None
        self._steps = 0

    @property
    def task(self) -> str:
        return self._task

    @property
    def instruction(self) -> str:
        return INSTRUCTIONS[self._task]

    @property
    def action_dim(self) -> int:
        return 4

    @property
    def max_steps(self) -> int:
        return int(self._env.max_path_length)

    @property
    def model(self) -> mujoco.MjModel:
        return self._env.model

    @property
    def data(self) -> mujoco.MjData:
        return self._env.data

    @property
    def ee_pos(self) -> np.ndarray:
        return np.array(self._env.get_endeff_pos(), dtype=np.float64)

    @property
    def policy_observation(self) -> np.ndarray:
        """Meta-World's 39-d goal-observable state vector (what the scripted experts read)."""
        if self._vector is None:
            raise RuntimeError("call reset(seed) first")
        return self._vector

    def reset(self, seed: int) -> Observation:
        self._env.seed(check_seed(seed))
        self._vector, _ = self._env.reset()
        self._steps = 0
        # Meta-World's reset moves bodies and the goal site in the model after its last
        # forward pass; recompute positions so the first frame shows the new scene.
        self._forward()
        return self.observe()

    def _advance(self, action: np.ndarray) -> tuple[bool, bool]:
        if self._vector is None:
            raise RuntimeError("call reset(seed) before step()")
        if self._steps >= self.max_steps:
            raise RuntimeError(f"episode reached max_steps={self.max_steps}; call reset(seed)")
        self._vector, _, _, truncated, info = self._env.step(action.astype(np.float32))
        self._steps += 1
        return bool(info["success"]), bool(truncated or self._steps >= self.max_steps)

    def get_state(self) -> np.ndarray:
        physics = np.empty(mujoco.mj_stateSize(self.model, _STATE_SPEC))
        mujoco.mj_getState(self.model, self.data, physics, _STATE_SPEC)
        return np.concatenate([physics, self.model.body_pos.ravel(), self.model.site_pos.ravel()])

    def set_state(self, state: np.ndarray) -> Observation:
        """Restore a stored state and observe it.

        Physics and the scene are restored exactly; Meta-World's task bookkeeping (goal,
        step count) is the last reset's, so stepping on is meaningful within that episode.
        """
        state = np.asarray(state, dtype=np.float64)
        model = self.model
        n_physics = mujoco.mj_stateSize(model, _STATE_SPEC)
        expected = n_physics + model.body_pos.size + model.site_pos.size
        if state.shape != (expected,):
            raise ValueError(f"state must have shape ({expected},) for {self._task}, got {state.shape}")
        model.body_pos[:] = state[n_physics : n_physics + model.body_pos.size].reshape(model.body_pos.shape)
        model.site_pos[:] = state[n_physics + model.body_pos.size :].reshape(model.site_pos.shape)
        mujoco.mj_setState(model, self.data, state[:n_physics], _STATE_SPEC)
        self._forward()
        if self._vector is not None:
            self._vector = self._env._get_obs()
        return self.observe()

    def _forward(self) -> None:
        """Recompute positions from the state, leaving the state itself bit for bit unchanged.

        ``mj_forward`` also refines the solver's warm start; the stored one is put back so that
        stepping on repeats a recorded trajectory exactly.
        """
        physics = np.empty(mujoco.mj_stateSize(self.model, _STATE_SPEC))
        mujoco.mj_getState(self.model, self.data, physics, _STATE_SPEC)
        mujoco.mj_forward(self.model, self.data)
        mujoco.mj_setState(self.model, self.data, physics, _STATE_SPEC)

    def _make_renderer(self) -> Renderer:
        return Renderer(self.model, CAMERAS, flip=UPSIDE_DOWN)

    def _close_simulator(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


@dataclass
class Expert:
    """Meta-World's scripted policy for ``task``: ``expert(env) -> action`` in [-1, 1]."""

    task: str
    policy: Policy

    def __call__(self, env: MetaWorldEnv) -> np.ndarray:
        if env.task != self.task:
            raise ValueError(f"expert for {self.task!r} was given an environment of {env.task!r}")
        with warnings.catch_warnings():
            # The scripted policies warn whenever their gain saturates; the action is clipped.
            warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
            action = self.policy.get_action(env.policy_observation)
        return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)


def expert(task: str) -> Expert:
    """Meta-World's scripted expert policy for ``task``."""
    name = canonical_task(task)
    return Expert(task=name, policy=ENV_POLICY_MAP[name]())
