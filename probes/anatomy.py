"""Imagination versus reality on closed-loop decisions, and the anatomy of failed episodes.

The refiner R(c_t, I_f_hat, a^0) (paper Sec. 3.5) learns on the world model's imagination I_f_hat
of the proposal a^0 and is asked, under the ``oracle`` intervention (``eva_lab.futures``), to read
the real consequence instead. This probe looks at both on the decisions the policy actually makes.

:func:`trace_rollouts` drives the one decision loop (``eva_lab.loop``, docs/architecture.md "The
decision loop") over the same seeded starts, flow noise and settings as the run's stored default
evaluation (``eval/<checkpoint>_refined_s<S>_k<K>[_t<T>].json``), with the oracle queried at every
decision (the proposal's whole chunk executed in a branch of the simulator, ``Env.branch``), and
keeps one :class:`DecisionTrace` per decision: the t+H imagination of the proposal, its true
consequence E(o_{t+H}), the current features, the refinement size, the consequence error of the
executed prefix (imagined o_{t+k} against the observed one, as the dashboard measures it) and the
end effector's true displacement over the H steps. It checks that every episode ends as in the
stored evaluation (the oracle's branches must not disturb the episode).

:func:`distributions` compares imagined and true t+H features as distributions (per-channel means
and spreads, per-token norms, a Frechet distance of token-pooled features) and the imagination's
error against copy-current, per decision and split by whether the robot moved (true displacement
> :data:`MOVED_M`). :func:`anatomy` traces failed episodes decision by decision and picks the
worst decisions (largest oracle consequence error), which :func:`draw_worst` shows decoded next to
the observed frames. Every interval is a 95% percentile bootstrap over episodes (decisions of one
episode are resampled together); every result names its seeds.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from eva_lab.envs import eval_seed, make_env
from eva_lab.futures import feature_mse
from eva_lab.loop import DecisionEvent
from eva_lab.run import RunDir
from eva_lab.stats import cluster_bootstrap, cluster_indices, resampled_interval, two_sample_bootstrap
from eva_lab.validate import choice, optional_positive_int, positive_int
from probes.common import open_run, provenance

MOVED_M = 0.01
"""A decision moved the robot when the end effector's true displacement over t..t+H exceeds this (metres)."""

N_BOOT = 2000
"""Bootstrap resamples (over episodes) of every mean's interval."""

N_BOOT_FRECHET = 200
"""Bootstrap resamples of a Frechet distance's interval (each one fits two Gaussians)."""

BOOT_SEED = 0
"""Seed of every bootstrap."""

TRACE_SERIES = ("refinement", "consequence_error", "oracle_error")
"""The per-decision series of a failed episode's trace (:func:`draw_traces`)."""

SPLITS = ("all", "moved", "still")
"""Decision groups of the error table: every decision, those that moved the robot, those that did not."""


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
    from eva_lab.eval.evaluate import stored_results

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


# -- statistics over episodes --------------------------------------------------------------------
def episode_interval(values: Sequence[float], keys: Sequence[Any], n_boot: int = N_BOOT) -> dict[str, Any]:
    """Mean of per-decision ``values`` and its 95% bootstrap interval over episodes (``keys``: each one's episode;
    :func:`eva_lab.stats.cluster_bootstrap`)."""
    return cluster_bootstrap(values, keys, n_boot, BOOT_SEED).to_dict()


def _keys(decisions: Sequence[DecisionTrace]) -> list[tuple[str, int]]:
    return [(d.task, d.episode) for d in decisions]


# -- imagination vs reality ----------------------------------------------------------------------
def _channel_summary(im_sum, im_sq, true_sum, true_sq, count) -> tuple[float, float]:
    """Mean |channel mean difference| and mean channel std ratio (imagined / true) from summed moments."""
    im_mean, true_mean = im_sum / count, true_sum / count
    im_std = np.sqrt(np.maximum(im_sq / count - im_mean**2, 0.0))
    true_std = np.sqrt(np.maximum(true_sq / count - true_mean**2, 0.0))
    ratio = im_std / np.maximum(true_std, 1e-12)
    return float(np.abs(im_mean - true_mean).mean()), float(ratio.mean())


def channel_statistics(decisions: Sequence[DecisionTrace]) -> dict[str, Any]:
    """Per-channel mean and spread of imagined vs true t+H features over every token of every decision."""
    imagined = torch.stack([d.imagined for d in decisions]).double()
    true = torch.stack([d.true for d in decisions]).double()
    moments = [x.sum(dim=1).numpy() for x in (imagined, imagined**2, true, true**2)]
    count = imagined.shape[1]
    keys = _keys(decisions)

    def summary(index: np.ndarray) -> tuple[float, float]:
        return _channel_summary(*(m[index].sum(axis=0) for m in moments), count * len(index))

    point = summary(np.arange(len(decisions)))
    boot = [summary(i) for i in cluster_indices(keys, N_BOOT_FRECHET, BOOT_SEED)]
    episodes = len(set(keys))
    return {
        "mean_abs_difference": resampled_interval(point[0], [b[0] for b in boot], len(decisions), episodes).to_dict(),
        "std_ratio": resampled_interval(point[1], [b[1] for b in boot], len(decisions), episodes).to_dict(),
        "channels": int(imagined.shape[-1]),
        "tokens_per_decision": int(count),
    }


def frechet(a: torch.Tensor, b: torch.Tensor, keys: Sequence[Any], n_boot: int = N_BOOT_FRECHET) -> dict[str, Any]:
    """Frechet distance of Gaussians fitted to paired rows ``a`` and ``b`` ``(D, d)``, bootstrapped over episodes.

    Resampling repeats decisions, which shrinks the fitted covariances' effective sample and biases
    the distance upward (a percentile interval can miss the point estimate), so the interval is
    the basic (reflected) bootstrap interval [2 F - q_97.5, 2 F - q_2.5], floored at 0.
    """
    from probes.fidelity import frechet_distance

    if a.shape[0] < 2:  # a Gaussian needs two decisions
        return {"mean": None, "low": None, "high": None, "n": int(a.shape[0]), "clusters": len(set(keys))}
    point = frechet_distance(a, b)
    boot = [frechet_distance(a[i], b[i]) for i in cluster_indices(keys, n_boot, BOOT_SEED)]
    stats = resampled_interval(point, boot, a.shape[0], len(set(keys)), basic=True).to_dict()
    return stats | {"low": max(0.0, stats["low"]), "high": max(0.0, stats["high"])}


def _error_split(decisions: Sequence[DecisionTrace]) -> dict[str, Any]:
    """Imagination error, copy-current error and their paired difference on ``decisions``."""
    keys = _keys(decisions)
    imagined = [d.oracle_error for d in decisions]
    copy = [d.copy_error for d in decisions]
    return {
        "decisions": len(decisions),
        "imagined_error": episode_interval(imagined, keys),
        "copy_current_error": episode_interval(copy, keys),
        "imagined_minus_copy": episode_interval(np.subtract(imagined, copy), keys),
    }


def distributions(traces: Traces) -> dict[str, Any]:
    """Imagined vs true t+H features on the traced decisions (module docstring; intervals over episodes)."""
    decisions = traces.decisions
    if not decisions:
        raise ValueError("the traces hold no decision to compare imagined and true futures on")
    keys = _keys(decisions)
    pooled = {name: torch.stack([getattr(d, name).mean(dim=0) for d in decisions]) for name in ("imagined", "true")}
    current = torch.stack([d.current_pooled for d in decisions])
    norms = {name: [getattr(d, f"{name}_norm") for d in decisions] for name in ("imagined", "true", "current")}
    groups = {
        "all": decisions,
        "moved": [d for d in decisions if d.moved],
        "still": [d for d in decisions if not d.moved],
    }
    return {
        "decisions": len(decisions),
        "episodes": len(set(keys)),
        "moved_threshold_m": MOVED_M,
        "channels": channel_statistics(decisions),
        "token_norms": {name: episode_interval(v, keys) for name, v in norms.items()}
        | {"imagined_minus_true": episode_interval(np.subtract(norms["imagined"], norms["true"]), keys)},
        "frechet": {
            "imagined_vs_true": frechet(pooled["true"], pooled["imagined"], keys),
            "current_vs_true": frechet(pooled["true"], current, keys),
        },
        "errors": {name: _error_split(group) if group else {"decisions": 0} for name, group in groups.items()},
        "seeds": traces.settings.get("seeds"),
    }


def _fmt(stat: dict[str, Any], digits: int = 4) -> str:
    if stat["mean"] is None:
        return "-"
    return f"{stat['mean']:.{digits}g} [{stat['low']:.{digits}g}, {stat['high']:.{digits}g}]"


def distributions_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """The error table: per decision group, n, imagination error, copy-current error and their difference."""
    headers = ["decisions", "n (episodes)", "imagined vs true", "copy-current vs true", "imagined - copy (95% CI)"]
    rows = []
    labels = {"all": "all", "moved": f"moved > {data['moved_threshold_m'] * 100:g} cm", "still": "did not move"}
    for name in SPLITS:
        split = data["errors"][name]
        if not split["decisions"]:
            rows.append([labels[name], "0", "-", "-", "-"])
            continue
        diff = split["imagined_minus_copy"]
        n = f"{split['decisions']} ({diff['clusters']})"
        rows.append([labels[name], n, _fmt(split["imagined_error"]), _fmt(split["copy_current_error"]), _fmt(diff)])
    f = data["frechet"]
    rows.append(
        [
            "Frechet (pooled tokens)",
            str(data["decisions"]),
            _fmt(f["imagined_vs_true"]),
            _fmt(f["current_vs_true"]),
            "-",
        ]
    )
    return headers, rows


def _compare(stat: dict[str, Any], more: str, less: str) -> str:
    if stat["low"] <= 0.0 <= stat["high"]:
        return f"not distinguishable at n = {stat['n']} ({stat['clusters']} episodes)"
    return more if stat["mean"] > 0 else less


def distributions_reading(data: dict[str, Any]) -> str:
    """One or two sentences read off :func:`distributions`' numbers."""
    parts = []
    for name, label in (("moved", "when the robot moved"), ("still", "when it did not")):
        split = data["errors"][name]
        if not split["decisions"]:
            parts.append("no decision moved the robot" if name == "moved" else "every decision moved the robot")
            continue
        diff = split["imagined_minus_copy"]
        verdict = _compare(diff, "worse than copy-current", "better than copy-current")
        parts.append(f"{label} ({split['decisions']} decisions) the imagination is {verdict} ({_fmt(diff)})")
    channels, f = data["channels"], data["frechet"]
    spread = f"Imagined futures have {channels['std_ratio']['mean']:.3g} times the true channel spread"
    if f["imagined_vs_true"]["mean"] is None:
        return f"On closed-loop decisions, {'; '.join(parts)}. {spread} (a Frechet distance needs two decisions)."
    return (
        f"On closed-loop decisions, {'; '.join(parts)}. {spread} and a Frechet distance of "
        f"{f['imagined_vs_true']['mean']:.4g} to the true ones (copy-current: {f['current_vs_true']['mean']:.4g})."
    )


# -- failure anatomy -----------------------------------------------------------------------------
@dataclass
class AnatomyResult:
    """Failed episodes decision by decision, the worst decisions, and how failures differ (JSON: :meth:`to_dict`).

    ``failed_episodes``: one dict per failed episode (task, episode, seed, decisions, mean refinement,
    mean and max oracle error, and its per-decision scalar ``trace``); ``failed_minus_succeeded``:
    the mean oracle error of failed minus successful episodes' decisions (bootstrap over episodes
    within each group); ``refinement_vs_error``: Spearman's rho between refinement size and oracle
    error over all decisions; ``worst``: the decisions :func:`draw_worst` shows; ``figure``: a note.
    """

    episodes: int
    failed: int
    success_check: dict[str, Any]
    failed_episodes: list[dict[str, Any]]
    failed_minus_succeeded: dict[str, Any] | None
    refinement_vs_error: dict[str, Any] | None
    worst: list[dict[str, Any]]
    figure: str
    settings: dict[str, Any]
    wall_s: float

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _failed_episode(episode: dict[str, Any], decisions: Sequence[DecisionTrace]) -> dict[str, Any]:
    errors = [d.oracle_error for d in decisions]
    return {
        **{k: episode[k] for k in ("task", "episode", "seed", "steps")},
        "decisions": len(decisions),
        "mean_refinement": float(np.mean([d.refinement for d in decisions])),
        "mean_oracle_error": float(np.mean(errors)),
        "max_oracle_error": float(np.max(errors)),
        "trace": [d.scalars() for d in decisions],
    }


def _group_difference(failed: Sequence[DecisionTrace], succeeded: Sequence[DecisionTrace]) -> dict[str, Any] | None:
    """Mean oracle error of ``failed`` minus ``succeeded`` decisions, resampling episodes within each group."""
    if not failed or not succeeded:
        return None
    a, b = np.array([d.oracle_error for d in failed]), np.array([d.oracle_error for d in succeeded])
    stat = two_sample_bootstrap(b, _keys(succeeded), a, _keys(failed), N_BOOT, BOOT_SEED).to_dict()
    return stat | {"failed_decisions": len(a), "succeeded_decisions": len(b)}


def _rank_correlation(decisions: Sequence[DecisionTrace]) -> dict[str, Any] | None:
    """Spearman's rho between refinement size and oracle error, bootstrapped over episodes."""
    if len(decisions) < 3:
        return None
    x, y = np.array([d.refinement for d in decisions]), np.array([d.oracle_error for d in decisions])
    keys = _keys(decisions)
    from probes.consequence import spearman

    boot = [spearman(x[i], y[i]) for i in cluster_indices(keys, N_BOOT_FRECHET, BOOT_SEED)]
    boot = [b for b in boot if np.isfinite(b)] or [float("nan")]
    return resampled_interval(spearman(x, y), boot, len(x), len(set(keys))).to_dict()


def worst_decisions(traces: Traces, worst: int) -> list[DecisionTrace]:
    """The ``worst`` decisions of failed episodes with the largest oracle error (those with images)."""
    failed = [d for d in traces.decisions if d.images is not None and not traces.episode_of(d)["success"]]
    return sorted(failed, key=lambda d: -d.oracle_error)[:worst]


def anatomy(traces: Traces, worst: int = 6) -> AnatomyResult:
    """The failure anatomy of ``traces``: failed episodes' traces, the ``worst`` decisions, failed vs successful."""
    positive_int("worst", worst)
    failed_keys = {(e["task"], e["episode"]) for e in traces.episodes if not e["success"]}
    failed = [d for d in traces.decisions if (d.task, d.episode) in failed_keys]
    succeeded = [d for d in traces.decisions if (d.task, d.episode) not in failed_keys]
    rows = [
        _failed_episode(e, [d for d in failed if (d.task, d.episode) == (e["task"], e["episode"])])
        for e in traces.episodes
        if (e["task"], e["episode"]) in failed_keys and e["decisions"]
    ]
    picked = worst_decisions(traces, worst)
    if not picked:
        note = "no failed episode, so no worst decision to show"
    elif traces.decoder:
        note = f"the {len(picked)} decisions of failed episodes with the largest oracle error, decoded"
    else:
        note = "skipped: the run has no diagnostic decoder (`eva-lab decoder train --run RUN`)"
    return AnatomyResult(
        episodes=len(traces.episodes),
        failed=len(failed_keys),
        success_check=traces.success_check,
        failed_episodes=rows,
        failed_minus_succeeded=_group_difference(failed, succeeded),
        refinement_vs_error=_rank_correlation(traces.decisions),
        worst=[{"task": d.task, "episode": d.episode, "seed": d.seed} | d.scalars() for d in picked],
        figure=note,
        settings=traces.settings,
        wall_s=traces.wall_s,
    )


def anatomy_rows(data: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    """Per failed episode: task, seed, decisions, mean refinement, mean and max oracle consequence error."""
    headers = ["task", "seed", "decisions", "mean refinement", "mean oracle error", "max oracle error"]
    rows = [
        [
            e["task"],
            str(e["seed"]),
            str(e["decisions"]),
            f"{e['mean_refinement']:.3g}",
            f"{e['mean_oracle_error']:.4g}",
            f"{e['max_oracle_error']:.4g}",
        ]
        for e in data["failed_episodes"]
    ]
    return headers, rows


def anatomy_reading(data: dict[str, Any]) -> str:
    """One or two sentences read off :func:`anatomy`'s numbers."""
    head = f"{data['failed']} of {data['episodes']} traced episodes failed"
    diff, rho = data["failed_minus_succeeded"], data["refinement_vs_error"]
    if diff is None:
        return head + "; there is no failed-vs-successful comparison."
    verdict = _compare(diff, "higher in failed episodes", "lower in failed episodes")
    line = f"{head}; the imagination's oracle error is {verdict} ({_fmt(diff)}, failed minus successful)."
    if rho is not None and np.isfinite(rho["mean"]):
        spans = rho["low"] <= 0.0 <= rho["high"]
        corr = (
            f"not distinguishable from 0 at n = {rho['n']}"
            if spans
            else f"{rho['mean']:+.2f} [{rho['low']:.2f}, {rho['high']:.2f}]"
        )
        line += f" Refinement size vs oracle error, Spearman rho: {corr}."
    return line


def draw_traces(data: dict[str, Any], limit: int = 8) -> Any:
    """One panel per failed episode (up to ``limit``): refinement size (right axis) and the two errors per decision."""
    from matplotlib.figure import Figure

    episodes = data["failed_episodes"][:limit]
    cols = min(4, max(1, len(episodes)))
    rows = max(1, -(-len(episodes) // cols))
    figure = Figure(figsize=(4.0 * cols, 2.8 * rows), layout="constrained")
    for k, episode in enumerate(episodes):
        ax = figure.add_subplot(rows, cols, k + 1)
        t = [d["t"] for d in episode["trace"]]
        ax.plot(t, [d["consequence_error"] for d in episode["trace"]], "o-", ms=3, label="consequence error (t+k)")
        ax.plot(t, [d["oracle_error"] for d in episode["trace"]], "s-", ms=3, label="oracle error (t+H)")
        twin = ax.twinx()
        twin.plot(t, [d["refinement"] for d in episode["trace"]], "^--", ms=3, color="tab:red", label="refinement")
        twin.set_ylabel("||a_ref - a_prop||", fontsize=7)
        ax.set_title(f"{episode['task']} seed {episode['seed']}", fontsize=8)
        ax.set_xlabel("t", fontsize=7)
        ax.set_ylabel("feature MSE", fontsize=7)
        if k == 0:
            lines = ax.get_legend_handles_labels()[0] + twin.get_legend_handles_labels()[0]
            ax.legend(lines, [line.get_label() for line in lines], fontsize=6)
    if not episodes:
        figure.add_subplot(1, 1, 1).text(0.5, 0.5, "no failed episode", ha="center", va="center")
    return figure


def draw_worst(traces: Traces, decoder: Any, worst: int = 6) -> Any | None:
    """The worst decisions of failed episodes: o_t, decoded imagined o_{t+H}, true o_{t+H}, decoded true features.

    The last column is the decoder's ceiling. ``None`` when ``decoder`` is None or no failed
    episode has a decision (the result's ``figure`` note says which).
    """
    from matplotlib.figure import Figure

    from decoders import tensor_to_images

    picked = worst_decisions(traces, worst)
    if decoder is None or not picked:
        return None
    with torch.no_grad():
        decoded = decoder(torch.stack([x for d in picked for x in (d.imagined, d.true)]))
    images = tensor_to_images(decoded, tuple(range(decoded.shape[1])))[0]  # first view
    titles = ("o_t (observed)", "imagined o_t+H (decoded)", "true o_t+H (observed)", "true o_t+H (decoded)")
    figure = Figure(figsize=(8.0, 2.2 * len(picked)), layout="constrained")
    for r, d in enumerate(picked):
        row = (d.images["current"], images[2 * r], d.images["true"], images[2 * r + 1])
        for c, image in enumerate(row):
            ax = figure.add_subplot(len(picked), 4, 4 * r + c + 1)
            ax.imshow(image)
            ax.set_xticks([]), ax.set_yticks([])
            if r == 0:
                ax.set_title(titles[c], fontsize=7)
            if c == 0:
                ax.set_ylabel(f"{d.task}\nseed {d.seed} t={d.t}\nerr {d.oracle_error:.3g}", fontsize=6)
    return figure
