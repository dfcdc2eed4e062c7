"""On-policy correction data: a checkpoint's closed-loop episodes, labelled by the scripted expert.

Beyond the paper: Stage 3 learns from Stage 2 proposals on demonstration frames, but in closed loop
the robot reaches states no demonstration contains. Meta-World's scripted experts can label any
state, so ``eva-lab collect --run RUN --on-policy stage3`` rolls the run's checkpoint out and records
the expert's chunk at every state it decides in.

Mixing rule (DAgger; Ross, Gordon and Bagnell 2011). DAgger's round i executes the mixture
pi_i = beta_i pi* + (1 - beta_i) pi_hat_i of the expert pi* and the learned policy pi_hat_i and
labels every visited state with the expert's action. Here the mixture is drawn per decision of the
one decision loop (:class:`eva_lab.loop.DecisionLoop`, wrapped around the run's agent by
:class:`MixingAgent`):

1. the checkpoint decides at o_t with the loop's own flow noise (:func:`eva_lab.loop.decision_noise`);
   ``stage3`` checkpoints decide their refined chunk, ``stage2`` ones their proposal;
2. the scripted expert's raw H-chunk from that very state is computed in a branch of the simulator
   (:func:`eva_lab.envs.metaworld_env.expert_chunk`), which leaves the episode as it was, bit for bit;
3. with probability beta -- :func:`mixing_draw`, seeded by (task, seed, decision) under a tag of its
   own, so independent of the flow noise -- the decision executes the expert's chunk, else the
   policy's; the loop executes its first K actions, clipped, and decides again.

With DAgger's schedule beta_i = p^i and p = 0.5, the first round after training on demonstrations
(i = 1) is the default beta = 0.5; beta = 0 is the pure policy (the episode is then the plain
decision loop's, bit for bit) and beta = 1 the expert alone. The scripted expert reads nothing but
the state, so executing its label chunk *is* the expert acting for K steps.

Seeds: episode i of a task starts from ``onpolicy_seed(seed + i)``, in ``[ONPOLICY_SEED_OFFSET,
HELDOUT_SEED_OFFSET)``: inside the training range, disjoint from the training demonstrations, the
held-out set and every evaluation start (test and validation). Every episode is kept, failures too:
the states where the policy fails are the ones a refiner must learn to correct, so nothing is retried.

Storage: ``RUN/onpolicy/demos.h5`` (:attr:`eva_lab.run.RunDir.onpolicy`) in the demonstration layout
(:mod:`eva_lab.data.demos`), as ``collect`` stores demonstrations: T frames and T actions, frame t the
observation (both views at the run's resolution, MuJoCo state, ee_pos) that a_t was chosen from,
``actions`` the actions actually executed (clipped), so (o_t, a_t, o_{t+1}) are real transitions, and
``dones`` True on the last step; the observation after the last action is not stored. The episode's
:class:`~eva_lab.data.labels.DecisionLabels` hold each decision's frame t, the expert's chunk there
and whether it was executed; ``success`` says whether the mixed rollout succeeded. File attributes:
``source="on-policy"``, the checkpoint and its tensor hash, beta, seed, K, the time limit and the
resolution; resuming under other values is refused. Each finished episode is committed at once
(:class:`~eva_lab.data.demos.DemoWriter`, per (task, seed)) and merged when the collection ends, so an
interrupted collection resumes and ends with the episodes of an uninterrupted one. ``eva-lab encode``
then encodes the folder (``RUN/onpolicy/features/``) and :func:`eva_lab.data.episodes.load_episodes`
reads it with its labels.

:func:`collect_onpolicy` is the library function (it writes ``RUN/onpolicy/collect.json`` and returns
the :class:`OnPolicySummary`, printing nothing); ``eva-lab collect --on-policy`` is the command over it.
"""

from __future__ import annotations

import hashlib
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, Executor, Future, wait
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from eva_lab.agent import EvaAgent, policy_sidecar
from eva_lab.data.demos import Demo, DemoFile, DemoWriter
from eva_lab.data.labels import DecisionLabels
from eva_lab.data.workers import InlineExecutor, check_workers, init_rollout_worker, process_pool
from eva_lab.envs.base import EVAL_SEED_OFFSET, HELDOUT_SEED_OFFSET, ONPOLICY_SEED_OFFSET, Observation, onpolicy_seed
from eva_lab.envs.metaworld_env import TASKS, MetaWorldEnv, expert_chunk
from eva_lab.eval.evaluate import checkpoint_name, demo_summary
from eva_lab.eval.rollout import single_thread
from eva_lab.loop import Agent, DecisionEvent, DecisionLoop, DecisionSettings
from eva_lab.run import RunDir, atomic_write_json
from eva_lab.stats.rates import SuccessRate
from eva_lab.train.load import check_against_run
from eva_lab.validate import non_negative_int, optional_positive_int, positive_int, probability

SOURCE = "on-policy"
"""``source`` attribute of an on-policy ``demos.h5``."""

MIXING_TAG = "dagger-mix"
"""Tag of :func:`mixing_draw`'s hash, so its draws are independent of the flow noise's (``eva_lab.loop.noise_seed``)."""

MODE_OF_STAGE = {2: "proposal", 3: "refined"}
"""The chunk a checkpoint of each stage executes: Stage 2 its proposal, Stage 3 its refinement."""


def mixing_draw(task: str, seed: int, decision: int) -> float:
    """The uniform [0, 1) draw that decides whether decision ``decision`` of the episode (``task``, ``seed``)
    executes the expert's chunk (when it is below beta); a stable hash, the same in every process."""
    digest = hashlib.sha256(f"{MIXING_TAG}|{task}|{seed}|{decision}".encode()).digest()
    return int.from_bytes(digest[:8], "little") / 2.0**64


@dataclass(frozen=True)
class MixedDecision:
    """One decision of the mixture: the policy's own decision, the expert's label and what is executed.

    ``actions`` (raw ``(H, d_a)``) is the expert's chunk ``expert_actions`` when ``executed_expert``,
    else the policy's chunk ``policy.actions``.
    """

    policy: Any
    actions: np.ndarray
    expert_actions: np.ndarray
    executed_expert: bool

    @property
    def timings_ms(self) -> dict[str, float]:
        """The policy's per-phase timings (the loop's latency includes the expert's labelling)."""
        return self.policy.timings_ms


class MixingAgent:
    """The decision loop's :class:`~eva_lab.loop.Agent` for DAgger's mixture (module docstring, steps 1-3).

    Wraps ``agent`` and labels the states of ``env``, the environment the loop drives; call
    :meth:`begin` with the start seed right after the loop's ``reset``, so the mixing draws are the
    episode's own.
    """

    def __init__(self, agent: Agent, env: MetaWorldEnv, beta: float) -> None:
        self.agent, self.env, self.beta = agent, env, probability("beta", beta)
        self._seed: int | None = None
        self._decision = 0

    @property
    def horizon(self) -> int:
        return self.agent.horizon

    @property
    def action_dim(self) -> int:
        return self.agent.action_dim

    def begin(self, seed: int) -> None:
        """Start the mixing draws of the episode started from ``seed``."""
        self._seed, self._decision = non_negative_int("seed", seed), 0

    def decide(
        self,
        observation: Observation,
        instruction: str,
        mode: str,
        steps: int | None,
        rounds: int,
        noise: torch.Tensor | None,
        refine: bool,
        encoded: Any,
        future: Any = None,
    ) -> MixedDecision:
        """The wrapped agent's decision (same noise), the expert's label from the state, and the mixture's choice."""
        if self._seed is None:
            raise RuntimeError("MixingAgent.begin(seed) must start the episode before its first decision")
        policy = self.agent.decide(
            observation,
            instruction,
            mode=mode,
            steps=steps,
            rounds=rounds,
            noise=noise,
            refine=refine,
            encoded=encoded,
            future=future,
        )
        label = expert_chunk(self.env, self.horizon)
        take = mixing_draw(self.env.task, self._seed, self._decision) < self.beta
        self._decision += 1
        executed = label if take else np.asarray(policy.actions, dtype=np.float32)
        return MixedDecision(policy=policy, actions=executed, expert_actions=label, executed_expert=take)

    def encode_observation(self, observation: Observation) -> Any:
        return self.agent.encode_observation(observation)


def roll_episode(agent: Agent, env: MetaWorldEnv, seed: int, settings: DecisionSettings, beta: float) -> Demo:
    """The on-policy episode of ``env.task`` from start ``seed``: the mixed decision loop, every frame kept."""
    mixer = MixingAgent(agent, env, beta)
    loop = DecisionLoop(mixer, env, settings, render_every_step=True)
    first = loop.reset(seed)
    mixer.begin(seed)
    events = []
    while not loop.finished:
        events.append(loop.step())
    return episode_demo(env, seed, first, events)


def episode_demo(env: MetaWorldEnv, seed: int, first: Observation, events: list[DecisionEvent]) -> Demo:
    """The stored episode: frame t is the observation a_t was chosen from, T frames for T executed actions."""
    after = [frame.observation for event in events for frame in event.frames]
    frames = [first, *after[:-1]]  # the observation after the last action is not stored (as in demonstrations)
    actions = np.concatenate([event.executed for event in events]).astype(np.float32)
    dones = np.zeros(len(actions), dtype=bool)
    dones[-1] = True
    labels = DecisionLabels(
        steps=np.array([event.t for event in events], dtype=np.int64),
        expert_actions=np.stack([event.decision.expert_actions for event in events]),
        executed_expert=np.array([event.decision.executed_expert for event in events], dtype=bool),
    )
    return Demo(
        key="",
        actions=actions,
        images={view: np.stack([frame.images[view] for frame in frames]) for view in env.views},
        ee_pos=np.stack([frame.ee_pos for frame in frames]),
        states=np.stack([frame.state for frame in frames]),
        dones=dones,
        task=env.task,
        instruction=env.instruction,
        seed=seed,
        success=bool(events[-1].success),
        labels=labels,
    )


# -- the plan --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RolloutSpec:
    """Everything a (worker) process needs to roll on-policy episodes; picklable."""

    run: Path
    checkpoint: str
    settings: DecisionSettings
    beta: float
    resolution: int


@dataclass(frozen=True)
class _Plan:
    """A checked request: the rollout spec, the run's tasks, the checkpoint's sidecar and the file attributes."""

    spec: RolloutSpec
    tasks: list[str]
    sidecar: dict[str, Any]
    attrs: dict[str, Any]


def _check_numbers(
    episodes_per_task: int, beta: float, seed: int, max_steps: int | None, execute: int, workers: int
) -> None:
    """Counts, the mixing probability, workers, and the on-policy seeds' room below the held-out seeds."""
    positive_int("episodes_per_task", episodes_per_task)
    probability("beta", beta)
    non_negative_int("seed", seed)
    optional_positive_int("max_steps", max_steps, "the task's own time limit")
    positive_int("execute", execute)
    check_workers(workers)
    room = HELDOUT_SEED_OFFSET - ONPOLICY_SEED_OFFSET
    if seed + episodes_per_task > room:
        raise ValueError(
            f"seed={seed} with episodes_per_task={episodes_per_task} needs on-policy seeds up to "
            f"{ONPOLICY_SEED_OFFSET + seed + episodes_per_task - 1}, but the held-out seeds start at "
            f"HELDOUT_SEED_OFFSET={HELDOUT_SEED_OFFSET}; use fewer episodes or a smaller seed"
        )


def _checkpoint(rundir: RunDir, checkpoint: str) -> tuple[str, dict[str, Any], int]:
    """The checkpoint's canonical name, verified sidecar (matching the run's config) and stage (2 or 3)."""
    name = checkpoint_name(checkpoint, "on_policy")
    sidecar = policy_sidecar(rundir.root, name)
    if rundir.has_config():
        check_against_run(rundir.checkpoint(name), sidecar, rundir.config())
    return name, sidecar, int(sidecar["metadata"]["stage"])


def _run_tasks(rundir: RunDir) -> tuple[list[str], int]:
    """The tasks of the run's demonstrations and their resolution; every task must have a scripted expert."""
    tasks, resolution, _ = demo_summary(rundir)
    if not tasks or resolution is None:
        raise ValueError(f"{rundir.demos} holds no demonstrations; collect them first (`eva-lab collect --run ...`)")
    unlabelled = [task for task in tasks if task not in TASKS]
    if unlabelled:
        raise ValueError(
            f"tasks {unlabelled} of {rundir.demos} have no scripted expert to label their states; on-policy "
            "collection needs Meta-World tasks"
        )
    return tasks, resolution


def _plan(
    run: Path, checkpoint: str, episodes_per_task: int, beta: float, seed: int, max_steps: int | None, execute: int
) -> _Plan:
    """Check the run, its demonstrations and the checkpoint (nothing is written); ``ValueError`` otherwise."""
    rundir = RunDir(run)
    if not rundir.root.is_dir():
        raise ValueError(
            f"run directory {rundir.root} does not exist; pass the --run folder that collect and train wrote"
        )
    if not rundir.demos.is_file():
        raise ValueError(
            f"{rundir.demos} does not exist: on-policy collection rolls out the run's own tasks; "
            f"collect demonstrations and train first (`eva-lab collect --run {rundir.root}`)"
        )
    name, sidecar, stage = _checkpoint(rundir, checkpoint)
    horizon = int(sidecar["config"]["action"]["horizon"])
    if execute > horizon:
        raise ValueError(f"execute K={execute} exceeds the chunk horizon H={horizon} of {name!r}; expected 1 <= K <= H")
    tasks, resolution = _run_tasks(rundir)
    settings = DecisionSettings(mode=MODE_OF_STAGE[stage], execute=execute, max_steps=max_steps)
    spec = RolloutSpec(rundir.root, name, settings, float(beta), resolution)
    attrs = {
        "source": SOURCE,
        "checkpoint": name,
        "checkpoint_sha256": str(sidecar.get("tensors_sha256", "")),
        "beta": float(beta),
        "seed": int(seed),
        "execute": int(execute),
        "max_steps": 0 if max_steps is None else int(max_steps),
        "resolution": resolution,
    }
    return _Plan(spec, tasks, sidecar, attrs)


# -- rolling out -----------------------------------------------------------------------------------
@dataclass
class _Rolled:
    """One finished episode and its wall seconds."""

    demo: Demo
    seconds: float


class _Roller:
    """One agent (loaded once) and the environment of the current task, rolling episodes one by one."""

    def __init__(self, spec: RolloutSpec) -> None:
        self.spec = spec
        self.agent = EvaAgent.from_run(spec.run, spec.checkpoint)
        self._env: MetaWorldEnv | None = None

    def _env_for(self, task: str) -> MetaWorldEnv:
        if self._env is None or self._env.task != task:
            self.close()
            self._env = MetaWorldEnv(task, resolution=self.spec.resolution, max_steps=self.spec.settings.max_steps)
        return self._env

    def roll(self, task: str, seed: int) -> _Rolled:
        start = time.perf_counter()
        demo = roll_episode(self.agent, self._env_for(task), seed, self.spec.settings, self.spec.beta)
        return _Rolled(demo, time.perf_counter() - start)

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


_WORKER_ROLLER: list[_Roller] = []
"""A worker process's roller (built by :func:`_init_worker`)."""


def _init_worker(spec: RolloutSpec) -> None:
    init_rollout_worker()
    torch.set_num_threads(1)
    _WORKER_ROLLER.append(_Roller(spec))


def _roll_in_worker(task: str, seed: int) -> _Rolled:
    return _WORKER_ROLLER[0].roll(task, seed)


@contextmanager
def _rollers(spec: RolloutSpec, workers: int) -> Iterator[tuple[Executor, Callable[[str, int], _Rolled]]]:
    """An executor and the function it runs per episode: in this process (one torch thread) or in workers."""
    if workers == 1:
        with single_thread():
            roller = _Roller(spec)
            try:
                yield InlineExecutor(), roller.roll
            finally:
                roller.close()
        return
    context = get_context("spawn")
    with process_pool(workers, context, _init_worker, (spec,)) as pool:
        yield pool, _roll_in_worker


def _roll_all(
    jobs: list[tuple[str, int]], spec: RolloutSpec, workers: int, writer: DemoWriter, progress: bool
) -> dict[str, float]:
    """Roll out every (task, seed) of ``jobs``, committing each episode as it finishes; rollout seconds per task."""
    seconds: dict[str, float] = {}
    if not jobs:
        return seconds
    queue = deque(jobs)
    with (
        _rollers(spec, workers) as (pool, roll),
        tqdm(total=len(jobs), desc="on-policy", unit="episode", disable=not progress) as bar,
    ):
        in_flight: dict[Future, str] = {}
        while queue or in_flight:
            while queue and len(in_flight) < 2 * workers - (workers == 1):
                task, seed = queue.popleft()
                in_flight[pool.submit(roll, task, seed)] = task
            finished, _ = wait(in_flight, return_when=FIRST_COMPLETED)
            for future in finished:
                task = in_flight.pop(future)
                rolled = future.result()
                writer.add(rolled.demo)
                seconds[task] = seconds.get(task, 0.0) + rolled.seconds
                bar.update(1)
    return seconds


# -- the summary -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class OnPolicyTask:
    """What ``RUN/onpolicy/demos.h5`` holds for one task (this call and earlier ones).

    ``success`` is the mixed rollouts' success (n, rate, Wilson interval; a mixture of policy and
    expert, not the policy's own success rate); ``expert_fraction`` the share of decisions that executed
    the expert's chunk; ``seconds`` this call's rollout wall time for the task.
    """

    episodes: int
    success: dict[str, Any]
    decisions: int
    expert_decisions: int
    expert_fraction: float
    steps: int
    seconds: float


@dataclass(frozen=True)
class OnPolicySummary:
    """The result of :func:`collect_onpolicy`; :meth:`to_dict` is the content of ``RUN/onpolicy/collect.json``."""

    per_task: dict[str, OnPolicyTask]
    episodes: int
    successes: int
    decisions: int
    expert_fraction: float
    steps: int
    source: str
    checkpoint: str
    checkpoint_sha256: str | None
    checkpoint_step: int | None
    mode: str
    beta: float
    execute: int
    max_steps: int | None
    episodes_per_task: int
    seed: int
    seeds: str
    workers: int
    new_episodes: int
    wall_seconds: float
    file_size_bytes: int

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _task_summary(demos: list[Demo], seconds: float) -> OnPolicyTask:
    decisions = sum(len(demo.labels) for demo in demos)
    expert = sum(int(demo.labels.executed_expert.sum()) for demo in demos)
    return OnPolicyTask(
        episodes=len(demos),
        success=SuccessRate.of([demo.success for demo in demos]).to_dict(),
        decisions=decisions,
        expert_decisions=expert,
        expert_fraction=round(expert / decisions, 4),
        steps=sum(demo.length for demo in demos),
        seconds=round(seconds, 2),
    )


def _stored(path: Path, tasks: list[str]) -> dict[str, list[Demo]]:
    """The stored episodes of each task (without images)."""
    stored: dict[str, list[Demo]] = {task: [] for task in tasks}
    with DemoFile(path) as demos:
        for key in demos.keys():
            demo = demos.read(key, images=False)
            stored.setdefault(demo.task, []).append(demo)
    return stored


def _seeds_text(seed: int) -> str:
    return (
        f"on-policy: episode i of each task starts from onpolicy_seed(seed + i) = {ONPOLICY_SEED_OFFSET} + {seed} + i, "
        f"in [{ONPOLICY_SEED_OFFSET}, {HELDOUT_SEED_OFFSET}): disjoint from the training demonstrations "
        f"[0, {ONPOLICY_SEED_OFFSET}), the held-out set [{HELDOUT_SEED_OFFSET}, {EVAL_SEED_OFFSET}) and the "
        f"evaluation starts ({EVAL_SEED_OFFSET} and above)"
    )


def collect_onpolicy(
    run: Path,
    checkpoint: str,
    episodes_per_task: int = 20,
    beta: float = 0.5,
    seed: int = 0,
    max_steps: int | None = None,
    execute: int = 8,
    workers: int = 1,
    progress: bool = True,
) -> OnPolicySummary:
    """Roll out ``checkpoint`` of ``run`` with DAgger's mixture into ``RUN/onpolicy/`` (module docstring); resumable.

    Every argument is checked before any file is written. Episode i of every task of the run's
    demonstrations starts from ``onpolicy_seed(seed + i)``, i < ``episodes_per_task``; those already
    stored are kept. ``beta`` is the probability that a decision executes the expert's chunk, ``execute``
    K, ``max_steps`` the time limit (None: the task's own), ``workers`` parallel processes. Writes
    ``RUN/onpolicy/demos.h5`` and ``collect.json``; returns the summary of everything stored; prints nothing.
    """
    _check_numbers(episodes_per_task, beta, seed, max_steps, execute, workers)
    plan = _plan(Path(run), checkpoint, episodes_per_task, beta, seed, max_steps, execute)
    target = RunDir(run).onpolicy
    writer = DemoWriter(target.demos, attrs=plan.attrs)  # reads (and checks) what is there, creates nothing
    wanted = [(task, onpolicy_seed(seed + i)) for task in plan.tasks for i in range(episodes_per_task)]
    jobs = [job for job in wanted if job not in writer.done]
    started = time.perf_counter()
    seconds = _roll_all(jobs, plan.spec, workers, writer, progress)
    # Only a collection that ran to its end merges; an interrupted one leaves its episodes in demos.h5.parts/.
    path = writer.close()
    stored = _stored(path, plan.tasks)
    per_task = {task: _task_summary(demos, seconds.get(task, 0.0)) for task, demos in stored.items()}
    decisions = sum(p.decisions for p in per_task.values())
    summary = OnPolicySummary(
        per_task=per_task,
        episodes=sum(p.episodes for p in per_task.values()),
        successes=sum(p.success["successes"] for p in per_task.values()),
        decisions=decisions,
        expert_fraction=round(sum(p.expert_decisions for p in per_task.values()) / decisions, 4),
        steps=sum(p.steps for p in per_task.values()),
        source=SOURCE,
        checkpoint=plan.spec.checkpoint,
        checkpoint_sha256=plan.sidecar.get("tensors_sha256"),
        checkpoint_step=plan.sidecar.get("metadata", {}).get("step"),
        mode=plan.spec.settings.mode,
        beta=float(beta),
        execute=execute,
        max_steps=max_steps,
        episodes_per_task=episodes_per_task,
        seed=seed,
        seeds=_seeds_text(seed),
        workers=workers,
        new_episodes=len(jobs),
        wall_seconds=round(time.perf_counter() - started, 2),
        file_size_bytes=path.stat().st_size,
    )
    atomic_write_json(target.collect_summary, summary.to_dict())
    return summary
