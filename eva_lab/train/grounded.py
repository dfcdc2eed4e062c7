"""Futures grounded in the simulator: Stage 3 data whose future is what a proposal really causes.

The paper's refiner R(c_t, I_f_hat, a^0) reads only the world model's imagination of the proposal
(Sec. 3.5, "Refinement supervision": Stage 3 never sees a ground-truth future). Meta-World
demonstrations store the MuJoCo state of every frame, so the true consequence of a sampled
proposal can be computed once, before training, and a refiner can be trained on it (beyond the
paper). :func:`ensure_grounded` does that for every frame t = 0 .. T-1 of every TRAINING
demonstration of ``RUN/demos.h5`` (never ``RUN/heldout``):

* Proposals. P samples a^0 of the run's Stage 2 checkpoint at frame t, from the feature cache's
  I_c of frame t and the instruction's cached text tokens (what Stage 3 training reads), with
  S = ``policy.euler_steps`` Euler steps from the flow noise :func:`proposal_noise` -- seeded per
  (demo key, t, p) by :data:`NOISE_SCHEME` through the stable hash of
  :func:`eva_lab.loop.decision_noise`. The rows (t, p) of a demo, frame-major, are sampled in
  batches of :data:`PROPOSAL_BATCH`.
* Futures. The demonstration is replayed in the task's environment at the run's resolution and
  views: ``reset(seed)``, then its stored actions one by one. Before frame t is used, the replayed
  state must equal the stored ``states[t]`` bit for bit (else a ``ValueError``: the demo does not
  replay, e.g. it was collected with another Meta-World version). From there each proposal's whole
  raw chunk (un-normalised with ``normalization.json``, clipped) is executed in a branch
  (:func:`eva_lab.futures.true_consequence`; the replay goes on undisturbed) and o_{t+H} is
  encoded by the run's frozen vision encoder exactly like the decision loop encodes an
  observation (:meth:`eva_lab.agent.EvaAgent.encode_observation`, one observation per call), so a
  grounded future is bit for bit the ``oracle`` future of the test-time loop. One observation
  per call is deliberate: the encoder's CPU kernels round differently at other batch sizes (one
  float16 step in a few tokens), and batching saves nothing here (16 ms per two-view 128 px
  observation alone, 19 ms in batches of 16, on the 2-core CPU).
* Cache. ``RUN/grounded/<identity>/`` with one safetensors file per demo (``<key>.safetensors``:
  ``proposals`` (T, P, H, d_a) float32 normalised, ``futures`` (T, P, N, d_v) float16, written
  atomically) and ``meta.json`` (the identity's fields, frames, P, seconds per phase, seconds per
  future, machine). ``identity`` is a short hash of everything the result depends on
  (:func:`identity_fields`): the Stage 2 tensors' hash from its sidecar, P, S, the vision encoder,
  resolution, views and the noise scheme. A retrained Stage 2 is another identity, so stale
  futures are never reused. Resume: a demo whose file is on disk (written for this identity and
  this demo's task, seed and length) is skipped; the others are computed and written one by one.

Cost (measured on the tests' tiny run: reach-v3, 64 px, two views, H = 8, EfficientNet-Lite0, one
torch thread, on the 2-core CPU shared with other jobs): 55 ms per future (one frame-sample) at a
load average of 2, 82 ms at 5; two thirds of it simulation (H physics steps and one two-view
render), one third encoding, about 1 % proposals. ``meta.json`` states the measured cost of every
cache (``seconds_per_future``, ``seconds_by_phase``, ``machine``).
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Iterator
from concurrent.futures import as_completed
from contextlib import contextmanager
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from tqdm.auto import tqdm

from eva_lab.agent import EvaAgent, raw_actions
from eva_lab.config import EvaConfig
from eva_lab.data.demos import Demo, DemoFile
from eva_lab.data.episodes import Episode, load_episodes
from eva_lab.data.workers import init_rollout_worker, process_pool
from eva_lab.encoders.feature_cache import FeatureCache
from eva_lab.envs import Env, make_env
from eva_lab.futures import true_consequence
from eva_lab.loop import decision_noise
from eva_lab.model.checkpoint import HASH_KEY
from eva_lab.provenance import hardware
from eva_lab.run import RunDir, atomic_path, atomic_write_json, json_text
from eva_lab.train.load import complete_checkpoint, saved_config, train_command
from eva_lab.validate import flag, path_component, positive_int

STAGE2 = "stage2"
"""The checkpoint whose proposals are grounded (the policy Stage 3 refines)."""

NOISE_SCHEME = "grounded-v1"
"""Version of the proposal-noise seeding (:func:`proposal_noise`); part of the identity."""

PROPOSAL_BATCH = 256
"""Rows (frame, sample) per proposal forward pass."""

META = "meta.json"
SUFFIX = ".safetensors"
PHASES = ("proposals", "simulation", "encoding")
"""The phases whose seconds ``meta.json`` reports."""


@dataclass(frozen=True)
class GroundedFutures:
    """The grounded futures of a run's training demonstrations for one identity (module docstring).

    ``root`` is ``RUN/grounded/<identity>``; ``keys`` the demos in ``demos.h5`` order; ``meta`` the
    content of ``meta.json`` (cost: ``seconds``, ``frames``, ``seconds_per_future``, ...).
    """

    root: Path
    identity: str
    samples: int
    keys: tuple[str, ...]
    meta: dict[str, Any]

    def for_episode(self, key: str) -> tuple[torch.Tensor, torch.Tensor]:
        """``(proposals, futures)`` of every frame of training demo ``key``.

        ``proposals`` (T, P, H, d_a) float32 normalised (as the refiner reads them), ``futures``
        (T, P, N, d_v) float16: the encoded o_{t+H} after executing proposal p from frame t.
        """
        if key not in self.keys:
            more = " ..." if len(self.keys) > 5 else ""
            raise ValueError(f"no grounded futures for demo {key!r}; expected one of {list(self.keys[:5])}{more}")
        tensors = load_file(str(demo_path(self.root, key)))
        return tensors["proposals"], tensors["futures"]


def proposal_noise(key: str, length: int, samples: int, horizon: int, action_dim: int) -> torch.Tensor:
    """The flow's initial noise of every (frame t, sample p) of demo ``key``: ``(T, P, H, d_a)`` float32.

    Row (t, p) is ``decision_noise(f"{NOISE_SCHEME}/{key}", t, p, H, d_a)``: N(0, I) from a torch
    generator seeded by the SHA-256 of ``"grounded-v1/<key>|<t>|<p>"`` (:func:`eva_lab.loop.noise_seed`),
    the same in every process.
    """
    scheme = f"{NOISE_SCHEME}/{key}"
    rows = [decision_noise(scheme, t, p, horizon, action_dim)[0] for t in range(length) for p in range(samples)]
    return torch.stack(rows).reshape(length, samples, horizon, action_dim)


def identity_fields(run_dir: str | Path, samples: int) -> dict[str, Any]:
    """Everything the grounded futures of ``run_dir`` with P = ``samples`` depend on (hashed into the identity).

    ``ValueError`` naming the train command when the run has no finished Stage 2 checkpoint.
    """
    positive_int("samples", samples)
    run = RunDir(Path(run_dir))
    sidecar = complete_checkpoint(run.root, STAGE2)
    if sidecar is None:
        raise ValueError(
            f"grounded futures need the run's finished Stage 2 checkpoint, and {run.checkpoint(STAGE2)} is missing "
            f"or unfinished; train it with {train_command(run.root, STAGE2)}"
        )
    if HASH_KEY not in sidecar:
        raise ValueError(
            f"the sidecar of {run.checkpoint(STAGE2)} has no tensor hash (an old checkpoint format); "
            f"retrain it with {train_command(run.root, STAGE2, restart=True)}"
        )
    config = saved_config(run.checkpoint(STAGE2), sidecar)
    return {
        "stage2_tensors_sha256": sidecar[HASH_KEY],
        "samples": int(samples),
        "euler_steps": config.policy.euler_steps,
        "vision_encoder": config.vision.encoder,
        "resolution": config.vision.resolution,
        "views": list(config.vision.views),
        "noise_scheme": NOISE_SCHEME,
    }


def identity(fields: dict[str, Any]) -> str:
    """The short hash (16 hex digits) of :func:`identity_fields`."""
    return hashlib.sha256(json_text(fields).encode()).hexdigest()[:16]


def demo_path(root: Path, key: str) -> Path:
    """The file of demo ``key`` in the cache folder ``root``."""
    return root / f"{path_component('demo key', key)}{SUFFIX}"


def ensure_grounded(run_dir: str | Path, samples: int = 1, progress: bool = True, workers: int = 1) -> GroundedFutures:
    """The grounded futures of every training demonstration of ``run_dir``, computing the missing ones.

    ``samples`` P proposals per frame; ``workers`` processes share the demos (each loads the
    model and its own environments once). Demos already on disk for this identity are skipped;
    ``meta.json`` is rewritten after each finished demo. Prints nothing (tqdm progress over frames).
    """
    positive_int("samples", samples)
    positive_int("workers", workers)
    flag("progress", progress)
    run = RunDir(Path(run_dir))
    fields = identity_fields(run.root, samples)
    name = identity(fields)
    root = run.grounded(name)
    demos = _training_demos(run)
    todo = {key: demo.length for key, demo in demos.items() if _done(root, key, name, demo) is None}
    if todo:
        job = _Job(str(run.root), str(root), name, samples)
        desc = f"grounded futures (P={samples})"
        with tqdm(total=sum(todo.values()), desc=desc, unit="frame", disable=not progress) as bar:
            _run(job, todo, workers, bar, lambda: _write_meta(root, fields, name, demos))
    meta = _write_meta(root, fields, name, demos)
    return GroundedFutures(root=root, identity=name, samples=samples, keys=tuple(demos), meta=meta)


class _DemoInfo(NamedTuple):
    """What identifies a demonstration's futures besides the identity: its task, start seed and length."""

    task: str
    seed: int | None
    length: int


def _training_demos(run: RunDir) -> dict[str, _DemoInfo]:
    """``key -> _DemoInfo`` of every training demonstration (``RUN/demos.h5``), after checking the run is encoded."""
    config = run.config()
    if not run.demos.is_file():
        raise ValueError(f"{run.demos} does not exist; collect demonstrations (`eva-lab collect --run {run.root}`)")
    try:
        FeatureCache.open(run.root, config.vision.encoder, config.vision.resolution, config.text.encoder)
    except FileNotFoundError as err:
        raise ValueError(f"grounded futures read the run's feature cache, but the run is not encoded: {err}") from None
    with DemoFile(run.demos) as demos:
        infos = [demos.read(key, images=False) for key in demos.keys()]
    return {demo.key: _DemoInfo(demo.task, demo.seed, demo.length) for demo in infos}


def _stored(path: Path) -> dict[str, Any] | None:
    """The metadata of one demo's file, or None when there is none or it cannot be read."""
    try:
        with safe_open(str(path), framework="pt") as handle:
            return json.loads((handle.metadata() or {})["grounded"])
    except (OSError, SafetensorError, KeyError, ValueError):
        return None


def _done(root: Path, key: str, name: str, demo: _DemoInfo) -> dict[str, Any] | None:
    """The metadata of demo ``key``'s file if it holds identity ``name``'s futures of this very demo, else None."""
    stored = _stored(demo_path(root, key))
    if stored is None or stored["identity"] != name:
        return None
    return stored if _DemoInfo(stored["task"], stored["seed"], stored["length"]) == demo else None


def _write_meta(root: Path, fields: dict[str, Any], name: str, demos: dict[str, _DemoInfo]) -> dict[str, Any]:
    """Write ``meta.json`` from the demo files on disk (the cost is summed over them) and return it."""
    stored = {key: _done(root, key, name, demo) for key, demo in demos.items()}
    per_demo = {key: value for key, value in stored.items() if value is not None}
    frames = sum(value["length"] for value in per_demo.values())
    futures = frames * fields["samples"]
    by_phase = {phase: sum(value["seconds"][phase] for value in per_demo.values()) for phase in PHASES}
    seconds = sum(by_phase.values())
    meta = {
        "identity": name,
        "fields": fields,
        "samples": fields["samples"],
        "demos": {key: {"frames": s["length"], "seconds": sum(s["seconds"].values())} for key, s in per_demo.items()},
        "complete": len(per_demo) == len(demos),
        "frames": frames,
        "futures": futures,
        "seconds": seconds,
        "seconds_by_phase": by_phase,
        "seconds_per_future": seconds / futures if futures else None,
        "machine": hardware(),
    }
    atomic_write_json(root / META, meta)
    return meta


# -- the work --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Job:
    """What a process needs to ground demos (plain values: it crosses into worker processes)."""

    run: str
    root: str
    identity: str
    samples: int


class _Clock:
    """Seconds per phase (:data:`PHASES`)."""

    def __init__(self) -> None:
        self.seconds = dict.fromkeys(PHASES, 0.0)

    @contextmanager
    def phase(self, name: str) -> Iterator[None]:
        start = time.perf_counter()
        yield
        self.seconds[name] += time.perf_counter() - start


class _Grounder:
    """The Stage 2 agent and one environment per task, kept for all the demos one process grounds."""

    def __init__(self, job: _Job) -> None:
        self.job = job
        self.agent = EvaAgent.from_run(job.run, STAGE2)
        self.envs: dict[str, Env] = {}

    @property
    def config(self) -> EvaConfig:
        return self.agent.config

    def env(self, task: str) -> Env:
        if task not in self.envs:
            vision = self.config.vision
            self.envs[task] = make_env(task, resolution=vision.resolution, views=vision.views)
        return self.envs[task]

    def ground(self, key: str, bar: tqdm | None) -> None:
        """Compute and write demo ``key``'s file (module docstring)."""
        run = RunDir(Path(self.job.run))
        episode = load_episodes(run.root, self.config, keys=[key])[0]
        with DemoFile(run.demos) as demos:
            demo = demos.read(key, images=False)
        _check_replayable(demo, run.demos)
        clock = _Clock()
        with clock.phase("proposals"):
            proposals = sample_proposals(self.agent, episode, self.job.samples)
        futures = self.futures(demo, proposals, clock, bar)
        stored = {
            "identity": self.job.identity,
            "key": key,
            "task": demo.task,
            "seed": demo.seed,
            "length": demo.length,
            "samples": self.job.samples,
            "seconds": clock.seconds,
        }
        with atomic_path(demo_path(Path(self.job.root), key)) as tmp:
            save_file({"proposals": proposals, "futures": futures}, str(tmp), metadata={"grounded": json.dumps(stored)})

    def futures(self, demo: Demo, proposals: torch.Tensor, clock: _Clock, bar: tqdm | None) -> torch.Tensor:
        """Encoded o_{t+H} of every proposal ``(T, P, H, d_a)`` from the replayed frames: ``(T, P, N, d_v)`` float16."""
        length, samples = proposals.shape[:2]
        raw = raw_actions(self.agent.normalizer, proposals.flatten(0, 1), single=False).reshape(proposals.shape)
        vision = self.config.vision
        out = torch.empty((length, samples, vision.num_tokens, vision.feature_dim), dtype=torch.float16)
        env = self.env(demo.task)
        with clock.phase("simulation"):
            env.reset(demo.seed)
        for t in range(length):
            check_replay(env, demo, t)
            for p in range(samples):
                with clock.phase("simulation"):
                    observation = true_consequence(env, raw[t, p])
                with clock.phase("encoding"):
                    out[t, p] = self.agent.encode_observation(observation).features.to(torch.float16)
            if t + 1 < length:
                with clock.phase("simulation"):
                    env.step(demo.actions[t], observe=False)
            if bar is not None:
                bar.update(1)
        return out

    def close(self) -> None:
        for env in self.envs.values():
            env.close()
        self.envs.clear()


def sample_proposals(agent: EvaAgent, episode: Episode, samples: int) -> torch.Tensor:
    """P proposals at every frame of ``episode``, from :func:`proposal_noise`: ``(T, P, H, d_a)`` float32 normalised.

    Rows (t, p), frame-major, in batches of :data:`PROPOSAL_BATCH`; I_c and the text tokens are
    the feature cache's (float16, read as float32 like every training batch).
    """
    config = agent.config
    horizon, dim = config.action.horizon, config.action.dim
    noise = proposal_noise(episode.key, episode.length, samples, horizon, dim).flatten(0, 1)
    features = episode.features.float().repeat_interleave(samples, dim=0)
    tokens, mask = episode.text_tokens.float()[None], episode.text_mask[None]
    parts = []
    for start in range(0, len(noise), PROPOSAL_BATCH):
        rows = slice(start, start + PROPOSAL_BATCH)
        count = len(noise[rows])
        decision = agent.model.act(
            features[rows].to(agent.device),
            tokens.expand(count, -1, -1).to(agent.device),
            mask.expand(count, -1).to(agent.device),
            steps=config.policy.euler_steps,
            mode="proposal",
            noise=noise[rows].to(agent.device),
        )
        parts.append(decision.proposal.float().cpu())
    return torch.cat(parts).reshape(episode.length, samples, horizon, dim)


def _check_replayable(demo: Demo, path: Path) -> None:
    """``ValueError`` unless ``demo`` stores a seed and one MuJoCo state per frame."""
    if demo.seed is None or demo.states is None or len(demo.states) != demo.length:
        raise ValueError(
            f"demo {demo.key!r} of {path} cannot be replayed: grounded futures need its start seed and the MuJoCo "
            f"state of each of its {demo.length} frames (seed {demo.seed!r}, "
            f"{'no' if demo.states is None else len(demo.states)} states)"
        )


def check_replay(env: Env, demo: Demo, t: int) -> None:
    """``ValueError`` unless ``env``, replayed to frame ``t`` of ``demo``, is exactly in the stored ``states[t]``."""
    state, stored = env.get_state(), np.asarray(demo.states[t])
    if state.shape == stored.shape and np.array_equal(state, stored):
        return
    difference = (
        f"largest difference {float(np.max(np.abs(state - stored))):.3g}"
        if state.shape == stored.shape
        else f"state sizes {state.shape} and {stored.shape}"
    )
    raise ValueError(
        f"demo {demo.key!r} ({demo.task}, seed {demo.seed}) does not replay: after reset({demo.seed}) and its first "
        f"{t} stored actions the simulator state differs from the stored states[{t}] ({difference}); it was probably "
        "collected with another Meta-World or MuJoCo version -- recollect it with this one (`eva-lab collect`)"
    )


def _run(job: _Job, todo: dict[str, int], workers: int, bar: tqdm, finished: Callable[[], Any]) -> None:
    """Ground every demo of ``todo`` (key -> frames), here or in ``workers`` processes; ``finished()`` after each."""
    if workers == 1:
        grounder = _Grounder(job)
        try:
            for key in todo:
                grounder.ground(key, bar)
                finished()
        finally:
            grounder.close()
        return
    context = get_context("spawn")
    with process_pool(min(workers, len(todo)), context, _init_worker, (job,)) as pool:
        pending = {pool.submit(_ground_in_worker, key): key for key in todo}
        for done in as_completed(pending):
            done.result()
            bar.update(todo[pending[done]])
            finished()


_WORKER: list[_Grounder] = []
"""The worker process's grounder (built once by :func:`_init_worker`)."""


def _init_worker(job: _Job) -> None:
    init_rollout_worker()
    torch.set_num_threads(1)
    _WORKER.append(_Grounder(job))


def _ground_in_worker(key: str) -> None:
    _WORKER[0].ground(key, None)
