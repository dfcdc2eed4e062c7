"""The anatomy probe's traces (:mod:`probes.anatomy`): closed-loop decisions with the oracle queried.

:func:`trace_rollouts` drives the decision loop over the seeded starts and settings of the run's
stored default evaluation, with the oracle queried at every decision, and keeps one
:class:`DecisionTrace` per decision (imagined and true t+H features, refinement size, the
consequence error of the executed prefix, the true displacement); it checks every episode's
success against the stored evaluation's. :func:`worst_decisions` picks the failed episodes'
decisions with the largest oracle error.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eva_lab.envs import eval_seed, make_env
from eva_lab.futures import feature_mse
from eva_lab.loop import DecisionEvent
from eva_lab.run import RunDir
from eva_lab.validate import choice, optional_positive_int
from probes.common import open_run, provenance

MOVED_M = 0.01
"""A decision moved the robot when the end effector's true displacement over t..t+H exceeds this (metres)."""

BOOT_SEED = 0
"""Seed of every bootstrap."""


@dataclass
class DecisionTrace:
    """One closed-loop decision and what followed it.

    ``imagined`` is the world model's t+H imagination of the proposal and ``true`` the encoded
    o_{t+H} after the proposal's whole chunk in a branch, both ``(N, d_v)``; ``current_pooled`` the
    token mean of I_c ``(d_v,)``. ``oracle_error`` = feature_mse(imagined, true), ``copy_error`` =
    feature_mse(current, true); ``consequence_error`` compares the imagination of the executed
    prefix (k actions) with the observed o_{t+k} (NaN for an episode's last decision when the episode
    ended mid-prefix, whose frame the loop does not render). Norms are mean per-token L2 norms. ``displacement``
    is ||ee(o_{t+H}) - ee(o_t)|| in metres. ``images`` (first view: o_t and true o_{t+H}) are kept
    for failed episodes only; ``state`` is the simulator state of o_t (the consequence part revisits it).
    """

    task: str
    episode: int
    seed: int
    index: int
    t: int
    executed: int
    refinement: float
    imagined: torch.Tensor
    true: torch.Tensor
    current_pooled: torch.Tensor
    oracle_error: float
    copy_error: float
    imagined_norm: float
    true_norm: float
    current_norm: float
    displacement: float
    state: np.ndarray | None = None
    consequence_error: float = float("nan")
    images: dict[str, np.ndarray] | None = None

    @property
    def moved(self) -> bool:
        return self.displacement > MOVED_M

    def scalars(self) -> dict[str, Any]:
        """The JSON-able numbers of this decision (no tensors, no images)."""
        names = ("index", "t", "executed", "refinement", "consequence_error", "oracle_error", "copy_error")
        return {name: getattr(self, name) for name in names} | {"displacement_m": self.displacement}


@dataclass
class Traces:
    """Every decision of a traced evaluation, its episodes, the settings and the success check.

    ``episodes`` holds one dict per episode (task, episode, seed, success, steps, decisions);
    ``success_check`` compares each success with the stored evaluation's; ``decoder`` says whether
    the run has a trained diagnostic decoder (for :func:`draw_worst`).
    """

    decisions: list[DecisionTrace]
    episodes: list[dict[str, Any]]
    settings: dict[str, Any]
    success_check: dict[str, Any]
    wall_s: float
    view: str
    decoder: bool
    provenance: dict[str, Any] = field(default_factory=dict)

    def episode_of(self, decision: DecisionTrace) -> dict[str, Any]:
        return self._by_key[(decision.task, decision.episode)]

    @functools.cached_property
    def _by_key(self) -> dict[tuple[str, int], dict[str, Any]]:
        return {(e["task"], e["episode"]): e for e in self.episodes}


# -- tracing -------------------------------------------------------------------------------------
class _Tracer:
    """The observer of :func:`trace_rollouts`: one :class:`DecisionTrace` per event, images of failed episodes only."""

    def __init__(self, agent: Any, split: str, view: str):
        self.agent, self.first_seed, self.view = agent, eval_seed(0, split), view
        self.decisions: list[DecisionTrace] = []
        self._pending: tuple[DecisionTrace, DecisionEvent] | None = None
        self._episode: list[DecisionTrace] = []

    def observe(self, event: DecisionEvent) -> None:
        if self._pending is not None:
            self._settle(event.decision.features)  # the next decision's input is the observed o_{t+k}
        if event.true_future is None or event.decision.decision.proposal_future is None:
            raise ValueError("a traced decision needs the oracle (query_oracle=True) and the proposal's imagination")
        imagined, true = event.decision.decision.proposal_future[0].cpu().float(), event.true_future.float()
        current = event.decision.features.float()
        record = DecisionTrace(
            task=event.task,
            episode=event.seed - self.first_seed,
            seed=event.seed,
            index=event.index,
            t=event.t,
            executed=len(event.executed),
            refinement=float(event.decision.refinement_size),
            imagined=imagined,
            true=true,
            current_pooled=current.mean(dim=0),
            oracle_error=float(feature_mse(imagined, true)),
            copy_error=float(feature_mse(current, true)),
            imagined_norm=_token_norm(imagined),
            true_norm=_token_norm(true),
            current_norm=_token_norm(current),
            displacement=float(np.linalg.norm(event.true_consequence.ee_pos - event.observation.ee_pos)),
            state=np.asarray(event.observation.state),
            images={"current": event.observation.images[self.view], "true": event.true_consequence.images[self.view]},
        )
        self._pending = (record, event)
        self._episode.append(record)

    def _settle(self, observed: torch.Tensor) -> None:
        """The pending decision's consequence error: the imagined executed prefix against ``observed`` o_{t+k}."""
        record, event = self._pending
        chunk = np.array(event.decision.actions, dtype=np.float32)
        chunk[: len(event.executed)] = event.executed  # what was applied: the clipped prefix
        imagined = self.agent.imagine_prefix(event.decision.features, [chunk], len(event.executed))[0]
        record.consequence_error = float(feature_mse(imagined, observed))
        self._pending = None

    def finish(self, result: Any) -> None:
        """After an episode: settle its last decision on its last frame; drop its images if it succeeded."""
        if self._pending is not None:
            last = self._pending[1].frames[-1].observation
            if last is None:  # the episode ended mid-prefix and the frame was never rendered
                self._pending = None
            else:
                self._settle(self.agent.encode_observation(last).features)
        for record in self._episode:
            if result.success:
                record.images = None
        self.decisions += self._episode
        self._episode = []


def _token_norm(features: torch.Tensor) -> float:
    """Mean L2 norm of the tokens of ``(N, d_v)`` features."""
    return float(torch.linalg.vector_norm(features, dim=-1).mean())


def _stored_default(run: RunDir, name: str, steps: int, split: str, max_steps: int | None) -> dict[str, Any] | None:
    """The run's stored default evaluation of ``name`` (refined, S=``steps``, no intervention), or None.

    Among the clean, one-round, own-world-model results of ``split`` (and ``max_steps`` when given),
    the one with the most episodes (then by name).
    """
    from eva_lab.eval.results import stored_results

    found = []
    for path, data in stored_results(run):
        s = data["settings"]
        plain = s.get("imagine_with") is None and "perturbation" not in s and "future" not in s
        same = (s.get("checkpoint"), s.get("mode"), s.get("steps"), s.get("rounds"), s.get("split")) == (
            name,
            "refined",
            steps,
            1,
            split,
        )
        if plain and same and (max_steps is None or s.get("max_steps") == max_steps):
            found.append((-len(data["episodes"]), path.name, data))
    if not found:
        return None
    _, file, data = min(found, key=lambda item: item[:2])
    return data | {"file": file}


def _success_check(stored: dict[str, Any] | None, identity: dict[str, Any], episodes: Sequence[Any]) -> dict[str, Any]:
    """Each traced episode's success against the stored evaluation's (same settings but the episode count)."""
    if stored is None:
        return {"stored": None, "compared": 0, "equal": None, "mismatches": [], "note": "no stored evaluation"}
    ignore = {"episodes_per_task"}
    theirs = {k: v for k, v in stored["settings"].items() if k not in ignore}
    ours = {k: v for k, v in identity.items() if k not in ignore}
    if theirs != ours:
        differ = sorted(k for k in theirs.keys() | ours.keys() if theirs.get(k) != ours.get(k))
        note = f"the stored evaluation differs in {differ}"
        return {"stored": stored["file"], "compared": 0, "equal": None, "mismatches": [], "note": note}
    known = {(e["task"], e["episode"]): e for e in stored["episodes"]}
    pairs = [(e, known[(e.task, e.episode)]) for e in episodes if (e.task, e.episode) in known]
    mismatches = [
        {"task": e.task, "episode": e.episode, "traced": e.success, "stored": s["success"]}
        for e, s in pairs
        if bool(e.success) != bool(s["success"])
    ]
    return {
        "stored": stored["file"],
        "compared": len(pairs),
        "equal": not mismatches,
        "mismatches": mismatches,
        "note": "success of every traced episode against the stored evaluation's",
    }


def _request(run: RunDir, checkpoint: str, episodes_per_task, max_steps, split: str):
    """The evaluation request to trace (the stored default's settings where the caller left None) and that result."""
    from eva_lab.eval.evaluate import EvalRequest, checkpoint_name, plan_evaluation

    name = checkpoint_name(checkpoint)
    steps = plan_evaluation(run, EvalRequest(checkpoint=name, split=split)).settings.steps
    stored = _stored_default(run, name, steps, split, max_steps)
    s = stored["settings"] if stored is not None else {}
    request = EvalRequest(
        checkpoint=name,
        mode="refined",
        episodes_per_task=episodes_per_task or s.get("episodes_per_task", EvalRequest.episodes_per_task),
        execute=s.get("execute", EvalRequest.execute),
        steps=steps,
        max_steps=max_steps if max_steps is not None else s.get("max_steps"),
        split=split,
        tasks=tuple(s.get("tasks", ())),
    )
    return request, stored


def trace_rollouts(
    run_dir: str | Path,
    checkpoint: str = "stage3",
    episodes_per_task: int | None = None,
    max_steps: int | None = None,
    split: str = "test",
    progress: bool = True,
    decoder_cache: Path | None = None,
) -> Traces:
    """Roll out the stored default evaluation's episodes again with the oracle queried and every decision traced.

    ``None`` takes the stored evaluation's episodes per task and time limit (the evaluation
    defaults when the run has none). Refined mode, the stored K and S; in-process, one torch thread.
    ``Traces.decoder`` says whether the run has a diagnostic decoder: its own, or the cached one of its
    encoder in ``decoder_cache`` (default: the user cache).
    """
    from decoders.cache import find_decoder
    from eva_lab.agent import EvaAgent
    from eva_lab.eval.evaluate import plan_evaluation
    from eva_lab.eval.rollout import run_episodes

    optional_positive_int("episodes_per_task", episodes_per_task, "the stored evaluation's")
    optional_positive_int("max_steps", max_steps, "the stored evaluation's")
    choice("split", split, ("test", "validation"))
    run, config = open_run(run_dir)
    request, stored = _request(run, checkpoint, episodes_per_task, max_steps, split)
    plan = plan_evaluation(run, request)
    if not plan.config.refiner.use_future:
        raise ValueError(f"checkpoint {plan.name!r} has no future branch, so its refiner reads no imagination to trace")
    agent = EvaAgent.from_run(run.root, plan.name)
    tracer = _Tracer(agent, split, plan.config.vision.views[0])
    env_factory = functools.partial(make_env, resolution=plan.identity["env_resolution"], max_steps=request.max_steps)
    start = time.perf_counter()
    episodes = run_episodes(
        plan.episodes,
        plan.settings,
        agent_factory=lambda: agent,
        env_factory=env_factory,
        observer=tracer.observe,
        on_result=tracer.finish,
        progress=progress,
        query_oracle=True,
        render_frames=False,
    )
    wall = time.perf_counter() - start
    keep = ("task", "episode", "seed", "success", "steps", "decisions")
    settings = {k: plan.identity[k] for k in ("checkpoint", "mode", "steps", "execute", "max_steps", "split", "tasks")}
    settings |= {"episodes_per_task": request.episodes_per_task, "env_resolution": plan.identity["env_resolution"]}
    settings["seeds"] = _seeds(split)
    return Traces(
        decisions=tracer.decisions,
        episodes=[{k: getattr(e, k) for k in keep} for e in episodes],
        settings=settings,
        success_check=_success_check(stored, plan.identity, episodes),
        wall_s=wall,
        view=tracer.view,
        decoder=find_decoder(run.root, decoder_cache) is not None,
        provenance=provenance(run, config, {plan.name: plan.sidecar}, BOOT_SEED),
    )


def _seeds(split: str) -> str:
    return (
        f"{split} split: episode i starts from seed {eval_seed(0, split)} + i; flow noise of decision j from "
        f"noise_seed(task, seed, j); bootstrap seed {BOOT_SEED}"
    )


def worst_decisions(traces: Traces, worst: int) -> list[DecisionTrace]:
    """The ``worst`` decisions of failed episodes with the largest oracle error (those with images)."""
    failed = [d for d in traces.decisions if d.images is not None and not traces.episode_of(d)["success"]]
    return sorted(failed, key=lambda d: -d.oracle_error)[:worst]
