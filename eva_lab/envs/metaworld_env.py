"""The 50 Meta-World v3 tasks behind the :class:`~eva_lab.envs.base.Env` protocol.

* Tasks by name, with or without the ``-v3`` suffix; named suites in :data:`SUITES`.
* Seeded fresh starts: each ``reset(seed)`` draws the object and goal positions from
  Meta-World's own randomisation, seeded by ``seed`` (the same seed gives the same start and
  the same images).
* Two cameras: the fixed ``corner`` camera (rendered upside down by MuJoCo, rotated by 180
  degrees here) is ``agentview``; the wrist ``gripperPOV`` camera is ``eye_in_hand``.
* Success is Meta-World's ``info["success"]``; actions are 4-d (xyz delta, gripper) in [-1, 1].
* :func:`expert` gives Meta-World's scripted policy for a task; :func:`expert_chunk` the chunk it
  would execute from the current state, stepped in a branch of the simulator.
* Start perturbations (for :mod:`eva_lab.envs.perturb`): ``reset(seed, hand_offset=..., spread=...)``
  moves the hand's start and widens the randomised start ranges, :meth:`MetaWorldEnv.add_distractors`
  adds free blocks to the scene and :meth:`MetaWorldEnv.place_distractors` puts them on the table.

The flattened state is MuJoCo's ``mjSTATE_INTEGRATION`` vector (time, qpos, qvel, activations,
warm start, controls, applied forces, mocap pose, ...) followed by ``model.body_pos`` and
``model.site_pos``, because Meta-World moves bodies and goal sites in the model at every reset.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS
from metaworld.policies import ENV_POLICY_MAP
from metaworld.policies.policy import Policy

from eva_lab.envs.base import VIEWS, Env, Observation, Renderer, check_seed
from eva_lab.envs.instructions import INSTRUCTIONS
from eva_lab.validate import finite_number, non_negative_int, positive_int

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

DISTRACTOR_HALF_SIZE = 0.02
"""Half side of a distractor block in metres (a 4 cm cube)."""
DISTRACTOR_MASS = 0.064
"""Mass of a distractor block in kg (water's density; Meta-World's models do not infer inertia from geoms)."""
DISTRACTOR_AREA = ((-0.35, 0.35), (0.45, 0.9))
"""x and y range (metres) of the table where distractors are placed."""
DISTRACTOR_CLEARANCE = 0.1
"""Least x-y distance (metres) of a distractor from the task's objects, its goal and the gripper."""
DISTRACTOR_TRIES = 200
_DISTRACTOR_COLOURS = ((0.85, 0.55, 0.1, 1.0), (0.2, 0.6, 0.85, 1.0), (0.6, 0.25, 0.65, 1.0))
_FLOOR_Z = -0.913
"""Height of Meta-World's floor plane; distractors wait there, behind the cameras, until placed."""


def _with_distractors(cls: type, count: int) -> type:
    """``cls`` whose MuJoCo model has ``count`` free blocks ``distractor0``, ... appended to the world.

    Appended bodies come after every task joint, so the task's own ``qpos`` indices stay valid.
    """

    def initialize_simulation(self: Any) -> tuple[mujoco.MjModel, mujoco.MjData]:
        spec = mujoco.MjSpec.from_file(self.fullpath)
        half = DISTRACTOR_HALF_SIZE
        for i in range(count):
            body = spec.worldbody.add_body(name=f"distractor{i}", pos=[-3.5, -3.5 + 0.2 * i, _FLOOR_Z + half])
            body.explicitinertial = True
            body.mass = DISTRACTOR_MASS
            body.inertia = [DISTRACTOR_MASS * (2 * half) ** 2 / 6] * 3
            body.add_freejoint(name=f"distractor{i}")
            body.add_geom(
                name=f"distractor{i}",
                type=mujoco.mjtGeom.mjGEOM_BOX,
                size=[half, half, half],
                rgba=_DISTRACTOR_COLOURS[i % len(_DISTRACTOR_COLOURS)],
            )
        model = spec.compile()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    return type(cls.__name__, (cls,), {"_initialize_simulation": initialize_simulation})


def _build(task: str, max_steps: int | None, distractors: int = 0) -> Any:
    """The Meta-World env of ``task``: goal-observable, freshly randomised starts from its seeded generator."""
    cls = ALL_V3_ENVIRONMENTS[task]
    env = (_with_distractors(cls, distractors) if distractors else cls)()
    env._partially_observable = False
    env.__dict__.pop("sawyer_observation_space", None)
    env._set_task_called = True
    env._freeze_rand_vec = False
    env.seeded_rand_vec = True
    if max_steps is not None:
        env.max_path_length = max_steps
    return env


SPREAD_BOUNDS = ((-0.35, 0.35), (0.4, 0.94))
"""x and y range (metres) a widened start range is clipped to: where the Sawyer's hand reaches at every
height (measured with the reach expert; beyond y = 0.94 it stalls short of low goals)."""


def _widened(space: Any, spread: float) -> Any:
    """``space`` (x, y, z triples) with every x and y range scaled by ``spread`` about its centre.

    A widened range is clipped to :data:`SPREAD_BOUNDS` but never narrower than before; heights are
    left alone (objects rest on the table, goals stay above it).
    """
    lo, hi = np.array(space.low, dtype=np.float64), np.array(space.high, dtype=np.float64)
    if lo.size % 3:
        raise ValueError(f"cannot widen a start space of {lo.size} values; expected x, y, z triples")
    centre, half = (lo + hi) / 2, (hi - lo) / 2 * spread
    axes = np.arange(lo.size) % 3
    flat = axes < 2
    low, high = np.array(SPREAD_BOUNDS).T
    lo[flat] = np.minimum(lo[flat], np.maximum(centre[flat] - half[flat], low[axes[flat]]))
    hi[flat] = np.maximum(hi[flat], np.minimum(centre[flat] + half[flat], high[axes[flat]]))
    return type(space)(lo, hi, dtype=np.float64)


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

    START_PERTURBATIONS = ("robot", "layout")

    def __init__(
        self,
        task: str,
        resolution: int = 128,
        views: Sequence[str] = VIEWS,
        max_steps: int | None = None,
    ) -> None:
        super().__init__(resolution, views)
        self._task = canonical_task(task)
        self._max_steps_set = None if max_steps is None else positive_int("max_steps", max_steps)
        self._env: Any = _build(self._task, self._max_steps_set)
        self._goal_space = self._env.goal_space
        self._distractors = 0
        self._vector: np.ndarray | None = None
        self._steps = 0

    @property
    def task(self) -> str:
        return self._task

    @property
    def instruction(self) -> str:
        return INSTRUCTIONS[self._task]

    @property
    def cameras(self) -> dict[str, str]:
        return dict(CAMERAS)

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

    def reset(self, seed: int, hand_offset: Sequence[float] | None = None, spread: float = 1.0) -> Observation:
        """Start episode ``seed``; ``hand_offset`` and ``spread`` change that start (default: unchanged).

        ``hand_offset`` (metres, x y z) moves the hand's start from the task's ``hand_init_pos``,
        clipped to the hand's reach (the mocap box). Meta-World's Sawyer follows a mocap target, so
        the offset moves that target before Meta-World's own 50-step settle: the hand starts there,
        and the arm's joints take the posture the mocap weld gives it (joint noise alone would not
        hold: the weld pulls the arm back to the same posture within that settle). ``spread`` > 1
        widens the x and y ranges from which objects and goals are drawn (see :func:`_widened`);
        for that episode :attr:`policy_observation` reports the goal unclipped (Meta-World clips it to
        the training goal range, which would send the scripted expert to the wrong place; its success
        test reads the true goal either way). Both change this start only; the draws still come
        from the env's generator seeded by ``seed``.
        """
        seed = check_seed(seed)
        spread = finite_number("spread", spread, low=1.0)
        offset = None if hand_offset is None else np.asarray(hand_offset, dtype=np.float64)
        if offset is not None and (offset.shape != (3,) or not np.all(np.isfinite(offset))):
            raise ValueError(f"hand_offset must be 3 finite numbers (metres), got {hand_offset!r}")
        unbounded = type(self._goal_space)(-np.inf, np.inf, shape=self._goal_space.shape, dtype=np.float64)
        self._env.goal_space = self._goal_space if spread == 1.0 else unbounded
        self._env.__dict__.pop("sawyer_observation_space", None)  # a cached property of goal_space
        with self._start_changed(offset, spread):
            self._env.seed(seed)
            self._vector, _ = self._env.reset()
        self._steps = 0
        # Meta-World's reset moves bodies and the goal site in the model after its last
        # forward pass; recompute positions so the first frame shows the new scene.
        self._forward()
        return self.observe()

    @contextlib.contextmanager
    def _start_changed(self, hand_offset: np.ndarray | None, spread: float) -> Iterator[None]:
        """The hand's start moved and the start ranges widened while inside (see :meth:`reset`)."""
        env = self._env
        hand, space = env.hand_init_pos, env._random_reset_space
        if hand_offset is not None:
            low, high = np.asarray(env.mocap_low, np.float64), np.asarray(env.mocap_high, np.float64)
            env.hand_init_pos = np.clip(np.asarray(hand, np.float64) + hand_offset, low, high)
        if spread != 1.0:
            env._random_reset_space = _widened(space, spread)
        try:
            yield
        finally:
            env.hand_init_pos, env._random_reset_space = hand, space

    @property
    def distractors(self) -> int:
        """How many distractor blocks the scene holds (:meth:`add_distractors`)."""
        return self._distractors

    def add_distractors(self, count: int) -> None:
        """Rebuild the scene with ``count`` free 4 cm blocks (waiting off the table until :meth:`place_distractors`).

        The model gains ``count`` free joints, so states of this env are longer than a clean one's;
        the task's bodies, joints and success test are unchanged. Call :meth:`reset` afterwards.
        """
        count = non_negative_int("distractor count", count)
        if count == self._distractors:
            return
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()
        self._env = _build(self._task, self._max_steps_set, count)
        self._goal_space = self._env.goal_space
        self._distractors, self._vector = count, None

    def place_distractors(self, rng: np.random.Generator) -> np.ndarray:
        """Put every distractor on the table at a free spot drawn from ``rng``; their ``(n, 3)`` positions.

        A spot is at least :data:`DISTRACTOR_CLEARANCE` from the task's objects, goal and gripper (in
        x-y), has the bare table right below it (a ray cast down) and the block resting just above
        that surface touches nothing (fixtures, walls, other blocks). Call it right after :meth:`reset`.
        """
        if self._vector is None:
            raise RuntimeError("call reset(seed) before place_distractors()")
        env = self._env
        keep = [np.asarray(env._get_pos_objects()).reshape(-1, 3), [env._target_pos], [env.tcp_center]]
        keep_xy = np.concatenate([np.asarray(k, np.float64).reshape(-1, 3) for k in keep])[:, :2]
        placed = [self._place(i, rng, keep_xy) for i in range(self._distractors)]
        self._forward()
        self._vector = env._get_obs()
        return np.array(placed).reshape(-1, 3)

    def _place(self, index: int, rng: np.random.Generator, keep_xy: np.ndarray) -> np.ndarray:
        model, data = self.model, self.data
        joint = model.joint(f"distractor{index}")
        adr, dof, geom = joint.qposadr[0], joint.dofadr[0], model.geom(f"distractor{index}").id
        table = model.body("tablelink").id
        (x0, x1), (y0, y1) = DISTRACTOR_AREA
        for _ in range(DISTRACTOR_TRIES):
            xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
            if np.min(np.linalg.norm(keep_xy - xy, axis=1)) < DISTRACTOR_CLEARANCE:
                continue
            yaw = rng.uniform(0, np.pi / 2)
            hit = np.array([-1], dtype=np.int32)
            drop = mujoco.mj_ray(model, data, [*xy, 1.0], [0, 0, -1], None, 1, joint.bodyid[0], hit)
            if hit[0] < 0 or model.geom_bodyid[hit[0]] != table:
                continue  # not above the bare table
            position = np.array([xy[0], xy[1], 1.0 - drop + DISTRACTOR_HALF_SIZE + 1e-4])
            data.qpos[adr : adr + 7] = [*position, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
            data.qvel[dof : dof + 6] = 0
            mujoco.mj_forward(model, data)
            if not np.any((data.contact.geom1 == geom) | (data.contact.geom2 == geom)):
                return position
        raise RuntimeError(
            f"no free spot for distractor {index} in {self._task} after {DISTRACTOR_TRIES} draws "
            f"(table area {DISTRACTOR_AREA}, clearance {DISTRACTOR_CLEARANCE} m)"
        )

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
        self._restore_state(state)
        return self.observe()

    def _restore_state(self, state: np.ndarray) -> None:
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

    def _branch_point(self) -> tuple:
        env = self._env
        point = (
            self._steps,
            None if self._vector is None else self._vector.copy(),
            env.curr_path_length,
            env.max_path_length,
            np.copy(env._prev_obs),
            None if env._last_stable_obs is None else np.copy(env._last_stable_obs),
            env._did_see_sim_exception,
        )
        env.max_path_length = np.iinfo(np.int64).max  # the time limit is lifted inside a branch
        return point

    def _return_to(self, point: tuple) -> None:
        env = self._env
        self._steps, self._vector = point[0], point[1]
        env.curr_path_length, env.max_path_length, env._prev_obs, env._last_stable_obs = point[2:6]
        env._did_see_sim_exception = point[6]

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


def expert_chunk(env: MetaWorldEnv, horizon: int) -> np.ndarray:
    """The scripted expert's raw ``(H, d_a)`` chunk from ``env``'s current state (probes' visited states).

    The expert of ``env.task`` acts ``horizon`` steps in :meth:`Env.branch`, a copy of the simulator:
    on exit the MuJoCo state, the step count and Meta-World's own bookkeeping (the policy
    observation, path length, previous observation) are restored bit for bit, and inside it the
    time limit is lifted, so the chunk is always H actions and the episode goes on exactly as if
    the expert had not been asked. The expert reads nothing but the state, so executing this chunk
    from that state is the expert acting.
    """
    positive_int("horizon", horizon)
    policy, actions = expert(env.task), []
    with env.branch():
        for _ in range(horizon):
            actions.append(policy(env))
            env.step(actions[-1], observe=False)
    return np.stack(actions).astype(np.float32)
