"""The parts of ``eva-lab probe verify`` (``probes.verify``) over the modules that measure them.

Each runner takes the run, the :class:`probes.verify.VerifySettings`, the parts measured so far and
the progress flag, and returns the part records to store (JSON-able dicts). :data:`TABLES` gives the
report, per stored part, its rows, its reading and what its samples were; :func:`figures` draws the
parts' figures from the stored records. The closed-loop decisions traced for ``distributions`` are
kept in this process only; the states the ``consequence`` part revisits are stored with them.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from eva_lab.run import RunDir
from probes import anatomy as anatomy_module
from probes import attribution as attribution_module
from probes import consequence as consequence_module
from probes import interventions as interventions_module
from probes.common import frames_word, save_figure
from probes.simulate import StatePoint
from probes.verify_table import closed_loop_reading, closed_loop_rows

if TYPE_CHECKING:
    from probes.verify import VerifySettings

WORST_FIGURE = "verify_worst"
"""The figure of the worst decisions of the failed episodes, decoded (drawn while the traces are in memory), by
its name for :meth:`eva_lab.run.RunDir.probe_figure`."""

INTRODUCTION = (
    "Test-time interventions on the refiner's future input, on the same decisions and the same flow noise "
    "(eva_lab.futures): imagined (the paper), oracle (the proposal's true consequence, from a branch of the "
    "simulator), current (nothing changes), mean (the training set's mean future), shuffled (another "
    "decision's imagination). The proposal is never changed; every row is paired with the imagined one."
)


def interventions(run: RunDir, settings: VerifySettings, done: dict[str, Any], progress: bool) -> dict[str, Any]:
    result = interventions_module.measure_interventions(
        run.root, max_frames=settings.max_frames, seed=settings.seed, progress=progress
    )
    return {"interventions": result.to_dict()}


def visited_states(decisions: list[Any], count: int, seed: int) -> list[dict[str, Any]]:
    """``count`` closed-loop decision states drawn without replacement, as JSON-able :class:`StatePoint` fields."""
    pick = np.random.default_rng(seed).permutation(len(decisions))[: min(count, len(decisions))]
    return [
        {
            "task": decisions[i].task,
            "seed": decisions[i].seed,
            "t": decisions[i].t,
            "key": f"{decisions[i].task}#{decisions[i].episode}",
            "state": np.asarray(decisions[i].state, dtype=np.float64).tolist(),
        }
        for i in sorted(pick)
    ]


def distributions(run: RunDir, settings: VerifySettings, done: dict[str, Any], progress: bool) -> dict[str, Any]:
    """Trace the default refiner's closed-loop decisions with oracle queries; imagination vs reality, anatomy."""
    traces = anatomy_module.trace_rollouts(
        run.root,
        episodes_per_task=settings.episodes_per_task,
        max_steps=settings.max_steps,
        progress=progress,
        decoder_cache=settings.decoder_cache,
    )
    anatomy = anatomy_module.anatomy(traces).to_dict()
    anatomy["worst_figure"] = _draw_worst(run, traces, settings.decoder_cache)
    records = {"distributions": anatomy_module.distributions(traces), "anatomy": anatomy}
    records["distributions"]["visited_states"] = visited_states(traces.decisions, settings.points // 2, settings.seed)
    records["distributions"]["wall_s"] = traces.wall_s
    return records


def _draw_worst(run: RunDir, traces: Any, decoder_cache: Path | None) -> str | None:
    from decoders.train import load_decoder

    decoder = load_decoder(run.root, decoder_cache) if traces.decoder else None
    figure = None if decoder is None else anatomy_module.draw_worst(traces, decoder)
    if figure is None:
        return None
    return save_figure(figure, run.probe_figure(WORST_FIGURE)).name


def consequence(run: RunDir, settings: VerifySettings, done: dict[str, Any], progress: bool) -> dict[str, Any]:
    """Consequence sensitivity at held-out states and, when traced, at states the policy visited."""
    visited = done.get("distributions", {}).get("visited_states", [])
    rollout = [StatePoint(v["task"], v["seed"], v["t"], np.asarray(v["state"]), "rollout", v["key"]) for v in visited]
    demos = consequence_module.measure_consequence(
        run.root, points=settings.points, candidates=settings.candidates, seed=settings.seed, progress=progress
    ).to_dict()
    if rollout:
        visited_result = consequence_module.measure_consequence(
            run.root, states=rollout, candidates=settings.candidates, seed=settings.seed, progress=progress
        ).to_dict()
        demos["sources"] += visited_result["sources"]
        demos["states"] += visited_result["states"]
    return {"consequence": demos}


def attribution(run: RunDir, settings: VerifySettings, done: dict[str, Any], progress: bool) -> dict[str, Any]:
    result = attribution_module.measure_attribution(
        run.root, max_frames=settings.attention_frames, seed=settings.seed, progress=progress
    )
    return {"attribution": result.to_dict()}


def figures(run: RunDir, parts: dict[str, Any]) -> dict[str, Any]:
    """The figures drawn from stored records: name -> matplotlib Figure (the worst decisions are already on disk)."""
    drawn = {}
    if "consequence" in parts:
        drawn["consequence"] = consequence_module.draw_consequence(parts["consequence"])
    if "anatomy" in parts and parts["anatomy"]["failed_episodes"]:
        drawn["traces"] = anatomy_module.draw_traces(parts["anatomy"])
    if "attribution" in parts:
        drawn["attribution"] = attribution_module.draw_attribution(parts["attribution"])
    return drawn


def stored_figures(parts: dict[str, Any]) -> dict[str, str]:
    """Figures a part saved while it ran: name -> file name in ``probes/``."""
    worst = parts.get("anatomy", {}).get("worst_figure")
    return {"worst": worst} if worst else {}


FIGURE_CAPTIONS = {
    "consequence": "Consequence sensitivity: imagined against true pairwise distances among the candidate chunks of "
    "each state, and each candidate kind's imagination error against copy-current (95% intervals over states).",
    "traces": "Failed episodes decision by decision: refinement size, consequence error of the executed prefix and "
    "oracle error of the t+H imagination.",
    "worst": "The worst decisions of failed episodes (largest oracle error): o_t, the decoded t+H imagination, the "
    "true o_t+H from the branched simulator and its decoded features (the decoder's ceiling).",
    "attribution": "Attention shares per layer: the refiner's proposal tokens on current / future / proposal tokens, "
    "the world model's future queries on current / action / future tokens, next to the uniform share.",
}


def _closed_loop_samples(data: dict[str, Any]) -> str:
    return f"n = {data['rows'][0]['success']['n']} paired episodes per row"


def seeds(part: str, data: dict[str, Any]) -> str:
    """The seeds a stored part used, in words."""
    if part in ("closed_loop", "distributions"):
        return f"{data.get('seeds')}; the same flow noise per decision in every row"
    if part == "anatomy":
        return str(data.get("settings", {}).get("seeds", "the traced evaluation's test starts"))
    return f"frame choice and proposal noise from seed {data.get('settings', {}).get('seed')}"


def _frames(frames: dict[str, Any], episodes: int) -> str:
    """``N held-out frames of E episodes`` -- or ``training`` frames, where the run had no held-out set."""
    return f"{frames['frames']} {frames_word(frames.get('source', ''))} frames of {episodes} episodes"


def _tables() -> dict[str, tuple[Callable, Callable, Callable]]:
    return {
        "closed_loop": (closed_loop_rows, closed_loop_reading, _closed_loop_samples),
        "interventions": (
            interventions_module.interventions_rows,
            interventions_module.interventions_reading,
            lambda d: _frames(d["frames"], d["frames"]["episodes"]),
        ),
        "consequence": (
            consequence_module.consequence_rows,
            consequence_module.consequence_reading,
            lambda d: (
                ", ".join(f"{s['source']}: {s['states']} states" for s in d["sources"])
                + f", {d['settings'].get('candidates')} candidates each"
            ),
        ),
        "distributions": (
            anatomy_module.distributions_rows,
            anatomy_module.distributions_reading,
            lambda d: f"{d['decisions']} closed-loop decisions of {d['episodes']} episodes",
        ),
        "anatomy": (
            anatomy_module.anatomy_rows,
            anatomy_module.anatomy_reading,
            lambda d: f"{d['failed']} failed of {d['episodes']} episodes",
        ),
        "attribution": (
            attribution_module.attribution_rows,
            attribution_module.attribution_reading,
            lambda d: _frames(d["frames"], d["episodes"]),
        ),
    }


def table(part: str) -> tuple[Callable, Callable, Callable]:
    """``(rows, reading, samples)`` of a stored part's table."""
    return _tables()[part]
